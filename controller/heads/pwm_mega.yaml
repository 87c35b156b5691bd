# Example head on seven PWM hobby servos (SG90/MG90S class) behind the animaface PWM bridge on an
# Arduino Mega (firmware/, docs/firmware.md): the board answers as a Dynamixel chain, one servo ID per
# pin (IDs 1-7 on D2, D3, D5, D6, D7, D8, D11). Angles are horn degrees from the pulse centre
# (1500 µs); the bridge's pulse_center_us / pulse_per_90deg_us / pulse_min_us / pulse_max_us set the
# calibration of each channel, and its default 1000-2000 µs range is ±45°: keep min/max_deg inside it.
schema_version: 1
name: pwm_mega
description: 'Example head on seven PWM hobby servos behind the animaface PWM bridge (Arduino Mega, Dynamixel
  Protocol 2.0 over USB at 1 Mbps). Limits and latencies are typical values, not a calibration: set each
  channel''s pulse range (docs/firmware.md) and measure the latencies on your head.'
bus: {kind: dynamixel, port: /dev/ttyACM0, baud: 1000000, protocol: '2.0'}
control_rate_hz: 50
servos:
- name: jaw
  id: 1
  model: PWM-BRIDGE
  direction: 1
  neutral_deg: 0
  min_deg: -3
  max_deg: 30
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.06}
  mapping:
    weights: {jawOpen: 1.0}
    curve:
    - [0, 0]
    - [0.5, 15]
    - [1, 28]
  torque_limit_nm: 0.18
- name: lip_upper
  id: 2
  model: PWM-BRIDGE
  direction: -1
  neutral_deg: 0
  min_deg: -20
  max_deg: 20
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {mouthUpperUpLeft: 0.5, mouthUpperUpRight: 0.5, mouthRollUpper: -0.6, mouthPressLeft: -0.25, mouthPressRight: -0.25}
    curve:
    - [-1, -18]
    - [0, 0]
    - [1, 18]
  torque_limit_nm: 0.18
- name: lip_lower
  id: 3
  model: PWM-BRIDGE
  direction: 1
  neutral_deg: 0
  min_deg: -20
  max_deg: 25
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {mouthLowerDownLeft: 0.5, mouthLowerDownRight: 0.5, mouthClose: -1.0, mouthRollLower: -0.5, mouthShrugLower: -0.4}
    curve:
    - [-1, -18]
    - [0, 0]
    - [1, 22]
  torque_limit_nm: 0.18
- name: corner_left
  sim_joint: corner_left_up  # the sim face plays this servo on that joint
  id: 4
  model: PWM-BRIDGE
  direction: 1
  neutral_deg: 0
  min_deg: -30
  max_deg: 30
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {mouthSmileLeft: 1.0, mouthFrownLeft: -0.8, mouthPucker: -0.6, mouthStretchLeft: 0.3}
    curve:
    - [-1, -25]
    - [0, 0]
    - [1, 25]
  torque_limit_nm: 0.18
- name: corner_right
  sim_joint: corner_right_up  # the sim face plays this servo on that joint
  id: 5
  model: PWM-BRIDGE
  direction: -1
  neutral_deg: 0
  min_deg: -30
  max_deg: 30
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {mouthSmileRight: 1.0, mouthFrownRight: -0.8, mouthPucker: -0.6, mouthStretchRight: 0.3}
    curve:
    - [-1, -25]
    - [0, 0]
    - [1, 25]
  torque_limit_nm: 0.18
- name: cheek_left
  id: 6
  model: PWM-BRIDGE
  direction: 1
  neutral_deg: 0
  min_deg: -5
  max_deg: 35
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {cheekPuff: 1.0, cheekSquintLeft: 0.6, mouthSmileLeft: 0.3}
    curve:
    - [0, 0]
    - [1, 30]
  torque_limit_nm: 0.18
- name: cheek_right
  id: 7
  model: PWM-BRIDGE
  direction: -1
  neutral_deg: 0
  min_deg: -5
  max_deg: 35
  max_speed_dps: 400
  max_accel_dps2: 8000
  latency: {dead_time_s: 0.03, time_constant_s: 0.05}
  mapping:
    weights: {cheekPuff: 1.0, cheekSquintRight: 0.6, mouthSmileRight: 0.3}
    curve:
    - [0, 0]
    - [1, 30]
  torque_limit_nm: 0.18
