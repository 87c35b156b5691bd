# Example Dynamixel XL330-M288 head: jaw, upper and lower lip, mouth corners, cheeks.
# Angles are joint degrees from neutral; the driver applies direction and homing.
schema_version: 1
name: dynamixel_xl330
description: 'Example head on seven Dynamixel XL330-M288 servos (Protocol 2.0, 1 Mbps, U2D2). Limits and latencies
  are typical values, not a calibration: run `animaface calibrate` on your head.'
bus: {kind: dynamixel, port: /dev/ttyUSB0, baud: 1000000, protocol: '2.0'}
control_rate_hz: 100
servos:
- name: jaw
  id: 1
  model: XL330-M288
  direction: 1
  neutral_deg: 0
  min_deg: -3
  max_deg: 30
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.05}
  mapping:
    weights: {jawOpen: 1.0}
    curve:
    - [0, 0]
    - [0.5, 15]
    - [1, 28]
  torque_limit_nm: 0.52
- name: lip_upper
  id: 2
  model: XL330-M288
  direction: -1
  neutral_deg: 0
  min_deg: -20
  max_deg: 20
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {mouthUpperUpLeft: 0.5, mouthUpperUpRight: 0.5, mouthRollUpper: -0.6, mouthPressLeft: -0.25, mouthPressRight: -0.25}
    curve:
    - [-1, -18]
    - [0, 0]
    - [1, 18]
  torque_limit_nm: 0.52
- name: lip_lower
  id: 3
  model: XL330-M288
  direction: 1
  neutral_deg: 0
  min_deg: -20
  max_deg: 25
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {mouthLowerDownLeft: 0.5, mouthLowerDownRight: 0.5, mouthClose: -1.0, mouthRollLower: -0.5, mouthShrugLower: -0.4}
    curve:
    - [-1, -18]
    - [0, 0]
    - [1, 22]
  torque_limit_nm: 0.52
- name: corner_left
  sim_joint: corner_left_up  # the sim face plays this servo on that joint
  id: 4
  model: XL330-M288
  direction: 1
  neutral_deg: 0
  min_deg: -30
  max_deg: 30
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {mouthSmileLeft: 1.0, mouthFrownLeft: -0.8, mouthPucker: -0.6, mouthStretchLeft: 0.3}
    curve:
    - [-1, -25]
    - [0, 0]
    - [1, 25]
  torque_limit_nm: 0.52
- name: corner_right
  sim_joint: corner_right_up  # the sim face plays this servo on that joint
  id: 5
  model: XL330-M288
  direction: -1
  neutral_deg: 0
  min_deg: -30
  max_deg: 30
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {mouthSmileRight: 1.0, mouthFrownRight: -0.8, mouthPucker: -0.6, mouthStretchRight: 0.3}
    curve:
    - [-1, -25]
    - [0, 0]
    - [1, 25]
  torque_limit_nm: 0.52
- name: cheek_left
  id: 6
  model: XL330-M288
  direction: 1
  neutral_deg: 0
  min_deg: -5
  max_deg: 35
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {cheekPuff: 1.0, cheekSquintLeft: 0.6, mouthSmileLeft: 0.3}
    curve:
    - [0, 0]
    - [1, 30]
  torque_limit_nm: 0.52
- name: cheek_right
  id: 7
  model: XL330-M288
  direction: -1
  neutral_deg: 0
  min_deg: -5
  max_deg: 35
  max_speed_dps: 600
  max_accel_dps2: 12000
  latency: {dead_time_s: 0.012, time_constant_s: 0.035}
  mapping:
    weights: {cheekPuff: 1.0, cheekSquintRight: 0.6, mouthSmileRight: 0.3}
    curve:
    - [0, 0]
    - [1, 30]
  torque_limit_nm: 0.52
