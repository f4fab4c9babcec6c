<!-- Flagship scene: the WAM's forearm camera must bring a flat 4-point target from the start
     image to the goal image; a box between camera and target occludes the target on the
     direct visual-servo path, while a path over the box keeps the target in clear view. -->
<mujoco model="wam_occlusion">
  <include file="wam.xml"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="1.45 0 0.62">
      <geom name="target_plate" type="box" size="0.005 0.14 0.11" material="target_mat" class="env"/>
      <geom name="target_stand" type="box" size="0.02 0.02 0.25" pos="0.03 0 -0.37" material="arm_dark" class="env"/>
      <site name="target_0" pos="-0.005 0.08 0.06"/>
      <site name="target_1" pos="-0.005 -0.09 0.07"/>
      <site name="target_2" pos="-0.005 -0.07 -0.06"/>
      <site name="target_3" pos="-0.005 0.06 -0.08"/>
      <geom class="marker" pos="-0.005 0.08 0.06" material="marker_mat"/>
      <geom class="marker" pos="-0.005 -0.09 0.07" material="marker_mat"/>
      <geom class="marker" pos="-0.005 -0.07 -0.06" material="marker_mat"/>
      <geom class="marker" pos="-0.005 0.06 -0.08" material="marker_mat"/>
    </body>
    <body name="obstacle" pos="1.1 0 0.6">
      <geom name="obstacle_box" type="box" size="0.04 0.09 0.12" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.04 -0.09 -0.12"/>
      <site name="obstacle_1" pos="0.04 -0.09 -0.12"/>
      <site name="obstacle_2" pos="-0.04 0.09 -0.12"/>
      <site name="obstacle_3" pos="0.04 0.09 -0.12"/>
      <site name="obstacle_4" pos="-0.04 -0.09 0.12"/>
      <site name="obstacle_5" pos="0.04 -0.09 0.12"/>
      <site name="obstacle_6" pos="-0.04 0.09 0.12"/>
      <site name="obstacle_7" pos="0.04 0.09 0.12"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.3 0.6 0 1.3"/>
    <key name="goal" qpos="-0.3 0.6 0 1.3"/>
  </keyframe>
</mujoco>
