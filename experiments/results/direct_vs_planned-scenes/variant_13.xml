<mujoco model="wam_variant">
  <include file="wam.xml"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="1.58648 0.03553 0.64488" quat="0.999715 0.000000 0.000000 -0.023853">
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
    <body name="obstacle" pos="0.87824 0.03756 0.79969">
      <geom name="obstacle_box" type="box" size="0.00901 0.02446 0.02589" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.00901 -0.02446 -0.02589"/>
      <site name="obstacle_1" pos="0.00901 -0.02446 -0.02589"/>
      <site name="obstacle_2" pos="-0.00901 0.02446 -0.02589"/>
      <site name="obstacle_3" pos="0.00901 0.02446 -0.02589"/>
      <site name="obstacle_4" pos="-0.00901 -0.02446 0.02589"/>
      <site name="obstacle_5" pos="0.00901 -0.02446 0.02589"/>
      <site name="obstacle_6" pos="-0.00901 0.02446 0.02589"/>
      <site name="obstacle_7" pos="0.00901 0.02446 0.02589"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.500114 0.394879 -0.395761 1.389850"/>
    <key name="goal" qpos="-0.248127 0.394879 0.152395 1.389850"/>
  </keyframe>
</mujoco>
