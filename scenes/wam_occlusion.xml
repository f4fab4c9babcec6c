<!-- Flagship scene (vmrrt.scenegen.Layout() defaults): the WAM's forearm camera must bring a flat
     4-point target from the start image to the goal image. J1 swings the camera sideways while J3
     turns it back; the small box (4.5 cm) hanging 0.3 m in front of the camera crosses the target in the image,
     so direct visual servoing from start to goal loses target points behind it, while a path that
     rises first keeps the target in clear view (tests/test_scenes.py checks both). -->
<mujoco model="wam_occlusion">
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
      <geom name="obstacle_box" type="box" size="0.01125 0.02250 0.02250" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.01125 -0.02250 -0.02250"/>
      <geom class="marker" pos="-0.01125 -0.02250 -0.02250" size="0.003" material="track_4"/>
      <site name="obstacle_1" pos="0.01125 -0.02250 -0.02250"/>
      <site name="obstacle_2" pos="-0.01125 0.02250 -0.02250"/>
      <geom class="marker" pos="-0.01125 0.02250 -0.02250" size="0.003" material="track_6"/>
      <site name="obstacle_3" pos="0.01125 0.02250 -0.02250"/>
      <site name="obstacle_4" pos="-0.01125 -0.02250 0.02250"/>
      <geom class="marker" pos="-0.01125 -0.02250 0.02250" size="0.003" material="track_8"/>
      <site name="obstacle_5" pos="0.01125 -0.02250 0.02250"/>
      <site name="obstacle_6" pos="-0.01125 0.02250 0.02250"/>
      <geom class="marker" pos="-0.01125 0.02250 0.02250" size="0.003" material="track_10"/>
      <site name="obstacle_7" pos="0.01125 0.02250 0.02250"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.400000 0.333627 -0.300000 1.479538"/>
    <key name="goal" qpos="-0.400000 0.333627 0.300000 1.479538"/>
  </keyframe>
</mujoco>
