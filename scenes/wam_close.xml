<!-- Harder than the flagship (issue 20): vmrrt.scenegen.Layout(obstacle_along=0.22, obstacle_half=1.5 x the
     flagship's), written by vmrrt.scenegen.build. The box (6.75 cm) hangs nearer the camera and is larger, so on
     most configurations where the target is in view and not occluded fewer than three of its corners are
     delivered (323 of 505 in a sample of the start-goal region). Flagship property kept (check_flagship): direct
     servoing with the true Jacobian is occluded on 22 % of its 60 steps, a path with >= 16 px true margin exists. -->
<mujoco model="wam_close">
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
    <body name="obstacle" pos="0.80503 0.00000 0.80467">
      <geom name="obstacle_box" type="box" size="0.01688 0.03375 0.03375" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.01688 -0.03375 -0.03375"/>
      <geom class="marker" pos="-0.01688 -0.03375 -0.03375" size="0.003" material="track_4"/>
      <site name="obstacle_1" pos="0.01688 -0.03375 -0.03375"/>
      <site name="obstacle_2" pos="-0.01688 0.03375 -0.03375"/>
      <geom class="marker" pos="-0.01688 0.03375 -0.03375" size="0.003" material="track_6"/>
      <site name="obstacle_3" pos="0.01688 0.03375 -0.03375"/>
      <site name="obstacle_4" pos="-0.01688 -0.03375 0.03375"/>
      <geom class="marker" pos="-0.01688 -0.03375 0.03375" size="0.003" material="track_8"/>
      <site name="obstacle_5" pos="0.01688 -0.03375 0.03375"/>
      <site name="obstacle_6" pos="-0.01688 0.03375 0.03375"/>
      <geom class="marker" pos="-0.01688 0.03375 0.03375" size="0.003" material="track_10"/>
      <site name="obstacle_7" pos="0.01688 0.03375 0.03375"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.400000 0.333627 -0.300000 1.479538"/>
    <key name="goal" qpos="-0.400000 0.333627 0.300000 1.479538"/>
  </keyframe>
</mujoco>
