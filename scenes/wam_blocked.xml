<!-- Blocked scene: the flagship layout with a box four times taller, so that no path keeps the
     target clear of it in the image; start and goal themselves are valid. -->
<mujoco model="wam_blocked">
  <include file="wam.xml"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="1.55000 0.00000 0.62000" quat="1.000000 0.000000 0.000000 0.000000">
      <geom name="target_plate" type="box" size="0.005 0.14 0.11" material="target_mat" class="env"/>
      <site name="target_0" pos="-0.005 0.08 0.06"/>
      <geom class="marker" pos="-0.005 0.08 0.06" material="track_0"/>
      <site name="target_1" pos="-0.005 -0.09 0.07"/>
      <geom class="marker" pos="-0.005 -0.09 0.07" material="track_1"/>
      <site name="target_2" pos="-0.005 -0.07 -0.06"/>
      <geom class="marker" pos="-0.005 -0.07 -0.06" material="track_2"/>
      <site name="target_3" pos="-0.005 0.06 -0.08"/>
      <geom class="marker" pos="-0.005 0.06 -0.08" material="track_3"/>
    </body>
    <body name="obstacle" pos="0.90054 0.00000 0.78100">
      <geom name="obstacle_box" type="box" size="0.01500 0.03000 0.12000" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.01500 -0.03000 -0.12000"/>
      <geom class="marker" pos="-0.01500 -0.03000 -0.12000" size="0.003" material="track_4"/>
      <site name="obstacle_1" pos="0.01500 -0.03000 -0.12000"/>
      <site name="obstacle_2" pos="-0.01500 0.03000 -0.12000"/>
      <geom class="marker" pos="-0.01500 0.03000 -0.12000" size="0.003" material="track_6"/>
      <site name="obstacle_3" pos="0.01500 0.03000 -0.12000"/>
      <site name="obstacle_4" pos="-0.01500 -0.03000 0.12000"/>
      <geom class="marker" pos="-0.01500 -0.03000 0.12000" size="0.003" material="track_8"/>
      <site name="obstacle_5" pos="0.01500 -0.03000 0.12000"/>
      <site name="obstacle_6" pos="-0.01500 0.03000 0.12000"/>
      <geom class="marker" pos="-0.01500 0.03000 0.12000" size="0.003" material="track_10"/>
      <site name="obstacle_7" pos="0.01500 0.03000 0.12000"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.400000 0.333627 -0.300000 1.479538"/>
    <key name="goal" qpos="-0.400000 0.333627 0.300000 1.479538"/>
  </keyframe>
</mujoco>
