<!-- Door closing (paper Section III): a panel on a vertical hinge inside a frame, with a handle.
     The hinge angle is 0 when closed and grows as the door swings open towards the robot (-y);
     pushing the panel's front face towards +y closes it. -->
<mujoco model="kpnerf_door">
  <include file="common.xml"/>
  <worldbody>
    <geom name="post_left" type="box" pos="-0.175 0.16 0.14" size="0.02 0.02 0.14" rgba="0.35 0.25 0.2 1"/>
    <geom name="post_right" type="box" pos="0.175 0.16 0.14" size="0.02 0.02 0.14" rgba="0.35 0.25 0.2 1"/>
    <geom name="lintel" type="box" pos="0 0.16 0.29" size="0.195 0.02 0.015" rgba="0.35 0.25 0.2 1"/>
    <body name="door" pos="-0.15 0.16 0.0">
      <joint name="door_hinge" type="hinge" axis="0 0 -1" range="0 1.5" damping="0.3"
             frictionloss="0.02" armature="0.01"/>
      <geom name="door_panel" type="box" pos="0.15 0 0.14" size="0.148 0.012 0.13" mass="0.5"
            rgba="0.25 0.6 0.35 1" contype="0" conaffinity="2"/>
      <geom name="door_handle" type="box" pos="0.26 -0.035 0.14" size="0.012 0.012 0.04" mass="0.02"
            rgba="0.9 0.75 0.2 1" contype="0" conaffinity="2"/>
      <geom name="handle_bar" type="box" pos="0.26 -0.02 0.14" size="0.006 0.012 0.006" mass="0.005"
            rgba="0.9 0.75 0.2 1"/>
    </body>
  </worldbody>
</mujoco>
