<!-- Barrett WAM, J1-J4, from the manual's DH parameters (standard DH, metres, radians).
     Shoulder frame 0.346 m above the base plate; a = 0, 0, 0.045, -0.045;
     alpha = -pi/2, pi/2, -pi/2, pi/2; d = 0, 0, 0.55, 0; forearm 0.3 m to the wrist.
     Body i holds joint i (axis z of DH frame i-1); its child sits at Tz(d_i) Tx(a_i) Rx(alpha_i).
     The camera `eye` sits on the forearm beyond the wrist, looking along the forearm.
     Boxes and capsules only: mjx.ray has no cylinder intersector.
     Viewable on its own; scenes include it at top level with <include file="wam.xml"/>.
     Classes: `arm` geoms collide only with `env` geoms (contacts grade paths); `marker` spheres
     (group 3) mark feature points for rendering and are excluded from rays and contacts. -->
<mujoco model="wam">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002"/>
  <default>
    <default class="arm">
      <geom contype="1" conaffinity="0" group="1"/>
    </default>
    <default class="env">
      <geom contype="0" conaffinity="1" group="0"/>
    </default>
    <default class="marker">
      <geom type="sphere" size="0.006" contype="0" conaffinity="0" group="3"/>
    </default>
  </default>
  <asset>
    <material name="arm_light" rgba="0.85 0.85 0.82 1"/>
    <material name="arm_dark" rgba="0.25 0.25 0.28 1"/>
    <material name="target_mat" rgba="0.95 0.95 0.95 1"/>
    <material name="obstacle_mat" rgba="0.75 0.2 0.15 1"/>
    <material name="marker_mat" rgba="0.1 0.3 1 1"/>
    <material name="floor_mat" rgba="0.55 0.6 0.55 1"/>
  </asset>
  <worldbody>

    <body name="wam_base" pos="0 0 0">
      <geom name="base_plate" type="box" size="0.12 0.12 0.05" pos="0 0 0.05" material="arm_dark" class="arm" contype="0"/>
      <geom name="base_column" type="capsule" fromto="0 0 0.08 0 0 0.26" size="0.09" material="arm_light" class="arm" contype="0"/>
      <body name="wam_link1" pos="0 0 0.346">
        <joint name="j1" type="hinge" axis="0 0 1" range="-2.6 2.6" limited="true" damping="1"/>
        <geom name="shoulder_yaw" type="capsule" fromto="0 0 -0.07 0 0 0.03" size="0.1" material="arm_light" class="arm"/>
        <body name="wam_link2" pos="0 0 0" quat="0.70710678 -0.70710678 0 0">
          <joint name="j2" type="hinge" axis="0 0 1" range="-2.0 2.0" limited="true" damping="1"/>
          <geom name="shoulder_pitch" type="capsule" fromto="0 0 -0.09 0 0 0.09" size="0.075" material="arm_dark" class="arm"/>
          <body name="wam_link3" pos="0 0 0" quat="0.70710678 0.70710678 0 0">
            <joint name="j3" type="hinge" axis="0 0 1" range="-2.8 2.8" limited="true" damping="1"/>
            <geom name="upper_arm" type="capsule" fromto="0 0 0.12 0 0 0.47" size="0.045" material="arm_light" class="arm"/>
            <body name="wam_link4" pos="0.045 0 0.55" quat="0.70710678 -0.70710678 0 0">
              <joint name="j4" type="hinge" axis="0 0 1" range="-0.9 3.1" limited="true" damping="1"/>
              <geom name="elbow" type="box" size="0.05 0.05 0.05" pos="0 0 0" material="arm_dark" class="arm"/>
              <geom name="forearm" type="capsule" fromto="-0.045 -0.08 0 -0.045 -0.27 0" size="0.035" material="arm_light" class="arm"/>
              <geom name="wrist" type="box" size="0.04 0.025 0.04" pos="-0.045 -0.3 0" material="arm_dark" class="arm"/>
              <camera name="eye" pos="-0.095 -0.36 0" xyaxes="0 0 -1 -1 0 0" fovy="50" resolution="640 480"/>
              <geom name="camera_body" type="box" size="0.015 0.02 0.02" pos="-0.095 -0.33 0" material="arm_dark" class="arm"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
