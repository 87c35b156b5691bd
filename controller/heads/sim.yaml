# The MuJoCo face (animaface.sim). Each servo drives the hinge joint of the same name in
# sim/face.xml; angles are joint degrees. Latencies differ per servo on purpose, so that
# latency compensation has something to do.
schema_version: 1
name: sim
description: Simulated face with jaw, lips, mouth corners and cheeks (sim/face.xml).
bus:
  kind: sim
control_rate_hz: 100
servos:
  - name: jaw
    id: 1
    model: sim
    neutral_deg: 0
    min_deg: -2
    max_deg: 25
    max_speed_dps: 500
    max_accel_dps2: 20000
    torque_limit_nm: 2.0
    latency: {dead_time_s: 0.020, time_constant_s: 0.040}
    mapping:
      weights: {jawOpen: 1.0}
      curve: [[0.0, 0.0], [0.5, 13.0], [1.0, 24.0]]
  - name: lip_upper
    id: 2
    model: sim
    neutral_deg: 0
    min_deg: -15
    max_deg: 20
    max_speed_dps: 600
    max_accel_dps2: 30000
    latency: {dead_time_s: 0.010, time_constant_s: 0.020}
    mapping:
      weights: {mouthUpperUpLeft: 0.5, mouthUpperUpRight: 0.5, mouthShrugUpper: 0.3, mouthClose: -2.0,
                mouthRollUpper: -0.6, mouthPressLeft: -0.25, mouthPressRight: -0.25}
      curve: [[-1.0, -14.0], [0.0, 0.0], [1.0, 18.0]]
  - name: lip_lower
    id: 3
    model: sim
    neutral_deg: 0
    min_deg: -15
    max_deg: 25
    max_speed_dps: 600
    max_accel_dps2: 30000
    latency: {dead_time_s: 0.010, time_constant_s: 0.020}
    mapping:
      # mouthClose = jawOpen must close the lips: the lower lip's short lever needs ~3.7° per
      # degree of jaw, so it has a large weight; beyond jawOpen ≈ 0.15 it runs out of range.
      weights: {mouthLowerDownLeft: 0.5, mouthLowerDownRight: 0.5, mouthClose: -6.0,
                mouthRollLower: -0.5, mouthShrugLower: -0.4, mouthPressLeft: -0.25,
                mouthPressRight: -0.25}
      curve: [[-1.0, -14.0], [0.0, 0.0], [1.0, 22.0]]
  - name: corner_left_wide
    id: 4
    model: sim
    neutral_deg: 0
    min_deg: -20
    max_deg: 20
    max_speed_dps: 500
    max_accel_dps2: 20000
    latency: {dead_time_s: 0.015, time_constant_s: 0.025}
    mapping:
      weights: {mouthStretchLeft: 1.0, mouthPucker: -0.8, mouthFunnel: -0.5,
                mouthLeft: 0.3, mouthRight: -0.3}
      curve: [[-1.0, -18.0], [0.0, 0.0], [1.0, 18.0]]
  - name: corner_left_up
    id: 5
    model: sim
    neutral_deg: 0
    min_deg: -20
    max_deg: 25
    max_speed_dps: 500
    max_accel_dps2: 20000
    latency: {dead_time_s: 0.015, time_constant_s: 0.025}
    mapping:
      weights: {mouthSmileLeft: 1.0, mouthFrownLeft: -1.0, mouthDimpleLeft: 0.2}
      curve: [[-1.0, -18.0], [0.0, 0.0], [1.0, 22.0]]
  - name: corner_right_wide
    id: 6
    model: sim
    neutral_deg: 0
    min_deg: -20
    max_deg: 20
    max_speed_dps: 500
    max_accel_dps2: 20000
    latency: {dead_time_s: 0.015, time_constant_s: 0.025}
    mapping:
      weights: {mouthStretchRight: 1.0, mouthPucker: -0.8, mouthFunnel: -0.5,
                mouthRight: 0.3, mouthLeft: -0.3}
      curve: [[-1.0, -18.0], [0.0, 0.0], [1.0, 18.0]]
  - name: corner_right_up
    id: 7
    model: sim
    neutral_deg: 0
    min_deg: -20
    max_deg: 25
    max_speed_dps: 500
    max_accel_dps2: 20000
    latency: {dead_time_s: 0.015, time_constant_s: 0.025}
    mapping:
      weights: {mouthSmileRight: 1.0, mouthFrownRight: -1.0, mouthDimpleRight: 0.2}
      curve: [[-1.0, -18.0], [0.0, 0.0], [1.0, 22.0]]
  - name: cheek_left
    id: 8
    model: sim
    neutral_deg: 0
    min_deg: -2
    max_deg: 30
    max_speed_dps: 300
    max_accel_dps2: 10000
    latency: {dead_time_s: 0.020, time_constant_s: 0.050}
    mapping:
      weights: {cheekPuff: 1.0, cheekSquintLeft: 0.5, mouthSmileLeft: 0.3}
      curve: [[0.0, 0.0], [1.0, 28.0]]
  - name: cheek_right
    id: 9
    model: sim
    neutral_deg: 0
    min_deg: -2
    max_deg: 30
    max_speed_dps: 300
    max_accel_dps2: 10000
    latency: {dead_time_s: 0.020, time_constant_s: 0.050}
    mapping:
      weights: {cheekPuff: 1.0, cheekSquintRight: 0.5, mouthSmileRight: 0.3}
      curve: [[0.0, 0.0], [1.0, 28.0]]
