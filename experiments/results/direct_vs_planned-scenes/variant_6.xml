<mujoco model="wam_variant">
  <include file="wam.xml"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="1.55382 -0.01567 0.60953" quat="0.999921 0.000000 0.000000 -0.012550">
      <geom name="target_plate" type="box" size="0.005 0.14 0.11" material="target_mat" class="env"/>
      <site name="target_0" pos="-0.005 0.08 0.06"/>
      <geom class="marker" pos="-0.005 0.08 0.06" material="marker_mat"/>
      <site name="target_1" pos="-0.005 -0.09 0.07"/>
      <geom class="marker" pos="-0.005 -0.09 0.07" material="marker_mat"/>
      <site name="target_2" pos="-0.005 -0.07 -0.06"/>
      <geom class="marker" pos="-0.005 -0.07 -0.06" material="marker_mat"/>
      <site name="target_3" pos="-0.005 0.06 -0.08"/>
      <geom class="marker" pos="-0.005 0.06 -0.08" material="marker_mat"/>
    </body>
    <body name="obstacle" pos="0.91535 -0.01371 0.77207">
      <geom name="obstacle_box" type="box" size="0.01048 0.02308 0.01986" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.01048 -0.02308 -0.01986"/>
      <site name="obstacle_1" pos="0.01048 -0.02308 -0.01986"/>
      <site name="obstacle_2" pos="-0.01048 0.02308 -0.01986"/>
      <site name="obstacle_3" pos="0.01048 0.02308 -0.01986"/>
      <site name="obstacle_4" pos="-0.01048 -0.02308 0.01986"/>
      <site name="obstacle_5" pos="0.01048 -0.02308 0.01986"/>
      <site name="obstacle_6" pos="-0.01048 0.02308 0.01986"/>
      <site name="obstacle_7" pos="0.01048 0.02308 0.01986"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.309461 0.376386 -0.236766 1.440230"/>
    <key name="goal" qpos="-0.431429 0.376386 0.354058 1.440230"/>
  </keyframe>
</mujoco>
