<mujoco model="wam_variant">
  <include file="wam.xml"/>
  <worldbody>
    <light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" class="env"/>
    <body name="target" pos="1.56927 0.03158 0.60755" quat="0.998964 0.000000 0.000000 -0.045500">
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
    <body name="obstacle" pos="0.88059 0.02709 0.78430">
      <geom name="obstacle_box" type="box" size="0.01055 0.02174 0.02583" material="obstacle_mat" class="env"/>
      <site name="obstacle_0" pos="-0.01055 -0.02174 -0.02583"/>
      <site name="obstacle_1" pos="0.01055 -0.02174 -0.02583"/>
      <site name="obstacle_2" pos="-0.01055 0.02174 -0.02583"/>
      <site name="obstacle_3" pos="0.01055 0.02174 -0.02583"/>
      <site name="obstacle_4" pos="-0.01055 -0.02174 0.02583"/>
      <site name="obstacle_5" pos="0.01055 -0.02174 0.02583"/>
      <site name="obstacle_6" pos="-0.01055 0.02174 0.02583"/>
      <site name="obstacle_7" pos="0.01055 0.02174 0.02583"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="start" qpos="0.539278 0.334109 -0.451693 1.486977"/>
    <key name="goal" qpos="-0.256234 0.334109 0.179143 1.486977"/>
  </keyframe>
</mujoco>
