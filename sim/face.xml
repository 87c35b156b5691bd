<!--
  The animaface simulated head: a stylised face with a servo-driven mouth.

  Frame: metres, head centre at the origin, the face looks toward -y, z is up, so the front
  camera (at -y, looking +y) shows the subject's left (+x) on the IMAGE RIGHT.
  Every moving part is a hinge named exactly as its servo in calibration/heads/sim.yaml, each
  driven by a position actuator of the same name. Signs (degrees, + first):
    jaw               + opens the mouth (chin down)
    lip_upper         + raises the upper lip
    lip_lower         + drops the lower lip relative to the jaw, - closes it up
    corner_*_wide     + stretches the corner outward, - puckers it inward
    corner_*_up       + smiles (corner up), - frowns
    cheek_*           + puffs / raises the cheek
  Joint ranges are a little wider than the profile's min/max; the actuators' ctrlrange,
  forcerange and gains are set again at load time by animaface.sim.face.FaceModel.
  Gravity and contacts are off: the parts are driven, never dropped or pushed. Sites:
  lip_upper_mid / lip_lower_mid (their vertical gap is the lip aperture), corner_left/right (the
  corner tips), cheek_left/right.
-->
<mujoco model="animaface_face">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 0" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="1280" offheight="960" fovy="30"/>
    <quality shadowsize="1024" offsamples="4"/>
    <headlight ambient="0.32 0.30 0.30" diffuse="0.30 0.30 0.30" specular="0.02 0.02 0.02"/>
    <map znear="0.01" zfar="20"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.42 0.52 0.62" rgb2="0.10 0.12 0.16"
             width="256" height="256"/>
    <material name="skin" rgba="0.93 0.74 0.62 1" specular="0.10" shininess="0.25"/>
    <material name="cheek" rgba="0.95 0.66 0.60 1" specular="0.10" shininess="0.25"/>
    <material name="lip" rgba="0.78 0.16 0.24 1" specular="0.35" shininess="0.6"/>
    <material name="cavity" rgba="0.16 0.02 0.04 1" specular="0" shininess="0"/>
    <material name="tongue" rgba="0.72 0.28 0.32 1" specular="0.2" shininess="0.4"/>
    <material name="teeth" rgba="0.97 0.96 0.90 1" specular="0.4" shininess="0.6"/>
    <material name="sclera" rgba="0.97 0.97 0.96 1" specular="0.5" shininess="0.8"/>
    <material name="iris" rgba="0.22 0.42 0.58 1" specular="0.5" shininess="0.8"/>
    <material name="pupil" rgba="0.02 0.02 0.03 1" specular="0.8" shininess="0.9"/>
    <material name="hair" rgba="0.24 0.15 0.09 1" specular="0.05" shininess="0.1"/>
    <material name="brow" rgba="0.20 0.12 0.07 1"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" material="skin" mass="0"/>
    <joint type="hinge" damping="0.0005" armature="0.00001"/>
    <position kp="1" kv="0.01"/>  <!-- placeholders: FaceModel sets kp, kv from each joint's inertia -->
    <site size="0.0015" rgba="0 1 0 0" group="4"/>
    <default class="moving">
      <geom mass="0.002"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="-0.18 -0.6 0.3" dir="0.18 0.6 -0.3" cutoff="18" exponent="1" diffuse="0.5 0.48 0.46"
           specular="0.15 0.15 0.15" castshadow="true"/>
    <light name="fill" pos="0.45 -0.5 0.1" dir="-0.45 0.5 -0.1" diffuse="0.25 0.25 0.28"
           specular="0 0 0" castshadow="false"/>
    <camera name="front" pos="0 -0.50 -0.031" xyaxes="1 0 0 0 0 1" fovy="27"/>
    <!-- "side" is for checking depth when editing this file -->
    <camera name="side" pos="-0.50 -0.04 -0.03" xyaxes="0 -1 0 0 0 1" fovy="30"/>

    <body name="head">
      <!-- skull, hair, ears, neck -->
      <geom name="cranium" type="ellipsoid" pos="0 0.01 0.035" size="0.078 0.098 0.108"/>
      <geom name="hair" type="ellipsoid" pos="0 0.022 0.062" size="0.082 0.1 0.096" material="hair"/>
      <geom name="ear_left" type="ellipsoid" pos="0.079 0.012 0.005" size="0.01 0.017 0.027"/>
      <geom name="ear_right" type="ellipsoid" pos="-0.079 0.012 0.005" size="0.01 0.017 0.027"/>
      <geom name="neck" type="cylinder" pos="0 0.025 -0.12" size="0.045 0.055"/>

      <!-- eyes and brows -->
      <geom name="eye_left" type="sphere" pos="0.032 -0.072 0.03" size="0.013" material="sclera"/>
      <geom name="iris_left" type="sphere" pos="0.032 -0.080 0.03" size="0.0072" material="iris"/>
      <geom name="pupil_left" type="sphere" pos="0.032 -0.0843 0.03" size="0.0036" material="pupil"/>
      <geom name="eye_right" type="sphere" pos="-0.032 -0.072 0.03" size="0.013" material="sclera"/>
      <geom name="iris_right" type="sphere" pos="-0.032 -0.080 0.03" size="0.0072" material="iris"/>
      <geom name="pupil_right" type="sphere" pos="-0.032 -0.0843 0.03" size="0.0036" material="pupil"/>
      <geom name="brow_left" type="capsule" fromto="0.016 -0.086 0.056 0.048 -0.078 0.060" size="0.0035" material="brow"/>
      <geom name="brow_right" type="capsule" fromto="-0.016 -0.086 0.056 -0.048 -0.078 0.060" size="0.0035" material="brow"/>

      <!-- nose and the mid-face that carries the upper lip -->
      <geom name="nose_bridge" type="capsule" fromto="0 -0.086 0.025 0 -0.097 -0.006" size="0.0065"/>
      <geom name="nose_tip" type="sphere" pos="0 -0.100 -0.010" size="0.0095"/>
      <geom name="nostril_left" type="sphere" pos="0.0075 -0.091 -0.013" size="0.0062"/>
      <geom name="nostril_right" type="sphere" pos="-0.0075 -0.091 -0.013" size="0.0062"/>
      <geom name="muzzle" type="ellipsoid" pos="0 -0.055 -0.030" size="0.046 0.035 0.030"/>
      <geom name="jowl_left" type="ellipsoid" pos="0.038 -0.024 -0.072" size="0.032 0.044 0.040"/>
      <geom name="jowl_right" type="ellipsoid" pos="-0.038 -0.024 -0.072" size="0.032 0.044 0.040"/>

      <!-- the mouth: dark cavity and upper teeth, fixed to the skull -->
      <geom name="cavity" type="ellipsoid" pos="0 -0.049 -0.072" size="0.032 0.012 0.030" material="cavity"/>
      <geom name="teeth_upper" type="box" pos="0 -0.072 -0.061" size="0.017 0.003 0.004" material="teeth"/>

      <body name="lip_upper" pos="0 -0.062 -0.048">
        <joint name="lip_upper" axis="-1 0 0" range="-17 22"/>
        <geom name="lip_upper" class="moving" type="ellipsoid" pos="0 -0.024 -0.0045" size="0.024 0.0085 0.0055"
              material="lip"/>
        <site name="lip_upper_mid" pos="0 -0.026 -0.010"/>
      </body>

      <!-- each mouth corner: a yaw hinge behind the mouth swings it out/in, and a hinge at the
           lip's end tilts the corner up (smile) or down (frown) -->
      <body name="corner_left_wide" pos="0.015 -0.052 -0.058">
        <joint name="corner_left_wide" axis="0 0 1" range="-22 22"/>
        <inertial pos="0 -0.03 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
        <body name="corner_left_up" pos="0 -0.034 0">
          <joint name="corner_left_up" axis="0 -1 0" range="-22 27"/>
          <geom name="corner_left" class="moving" type="ellipsoid" pos="0.011 0 0" size="0.0115 0.0045 0.0036"
                material="lip"/>
          <site name="corner_left" pos="0.022 0 0"/>
        </body>
      </body>
      <body name="corner_right_wide" pos="-0.015 -0.052 -0.058">
        <joint name="corner_right_wide" axis="0 0 -1" range="-22 22"/>
        <inertial pos="0 -0.03 0" mass="0.001" diaginertia="1e-7 1e-7 1e-7"/>
        <body name="corner_right_up" pos="0 -0.034 0">
          <joint name="corner_right_up" axis="0 1 0" range="-22 27"/>
          <geom name="corner_right" class="moving" type="ellipsoid" pos="-0.011 0 0" size="0.0115 0.0045 0.0036"
                material="lip"/>
          <site name="corner_right" pos="-0.022 0 0"/>
        </body>
      </body>

      <body name="cheek_left" pos="0.030 -0.060 -0.002">
        <joint name="cheek_left" axis="0 -1 0" range="-4 33"/>
        <geom name="cheek_left" class="moving" type="ellipsoid" pos="0.022 -0.008 -0.016" size="0.019 0.016 0.016"
              material="cheek"/>
        <site name="cheek_left" pos="0.022 -0.008 -0.016"/>
      </body>
      <body name="cheek_right" pos="-0.030 -0.060 -0.002">
        <joint name="cheek_right" axis="0 1 0" range="-4 33"/>
        <geom name="cheek_right" class="moving" type="ellipsoid" pos="-0.022 -0.008 -0.016" size="0.019 0.016 0.016"
              material="cheek"/>
        <site name="cheek_right" pos="-0.022 -0.008 -0.016"/>
      </body>

      <!-- the jaw: chin, lower teeth, tongue and the lower lip on its own hinge -->
      <body name="jaw" pos="0 0.010 -0.034">
        <joint name="jaw" axis="1 0 0" range="-4 28" armature="0.00002"/>
        <geom name="jaw_face" class="moving" type="ellipsoid" pos="0 -0.040 -0.058" size="0.046 0.050 0.034"/>
        <geom name="chin" class="moving" type="ellipsoid" pos="0 -0.050 -0.066" size="0.030 0.040 0.020"/>
        <geom name="teeth_lower" class="moving" type="box" pos="0 -0.080 -0.030" size="0.015 0.003 0.0035"
              material="teeth"/>
        <geom name="tongue" class="moving" type="ellipsoid" pos="0 -0.064 -0.036" size="0.022 0.016 0.006"
              material="tongue"/>
        <body name="lip_lower" pos="0 -0.070 -0.036">
          <joint name="lip_lower" axis="1 0 0" range="-17 27"/>
          <geom name="lip_lower" class="moving" type="ellipsoid" pos="0 -0.024 0.005" size="0.022 0.0095 0.0068"
                material="lip"/>
          <site name="lip_lower_mid" pos="0 -0.026 0.012"/>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- ctrlrange is in radians (MJCF does not convert it): the profile's min_deg..max_deg -->
  <actuator>
    <position name="jaw" joint="jaw" ctrlrange="-0.0349 0.4363" forcerange="-2 2"/>
    <position name="lip_upper" joint="lip_upper" ctrlrange="-0.2618 0.3491" forcerange="-0.5 0.5"/>
    <position name="lip_lower" joint="lip_lower" ctrlrange="-0.2618 0.4363" forcerange="-0.5 0.5"/>
    <position name="corner_left_wide" joint="corner_left_wide" ctrlrange="-0.3491 0.3491" forcerange="-0.5 0.5"/>
    <position name="corner_left_up" joint="corner_left_up" ctrlrange="-0.3491 0.4363" forcerange="-0.5 0.5"/>
    <position name="corner_right_wide" joint="corner_right_wide" ctrlrange="-0.3491 0.3491" forcerange="-0.5 0.5"/>
    <position name="corner_right_up" joint="corner_right_up" ctrlrange="-0.3491 0.4363" forcerange="-0.5 0.5"/>
    <position name="cheek_left" joint="cheek_left" ctrlrange="-0.0349 0.5236" forcerange="-0.5 0.5"/>
    <position name="cheek_right" joint="cheek_right" ctrlrange="-0.0349 0.5236" forcerange="-0.5 0.5"/>
  </actuator>
</mujoco>
