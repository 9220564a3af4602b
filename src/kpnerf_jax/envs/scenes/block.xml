<!-- Block pushing (paper Section III): two 5 cm blocks on free joints; the red one is the target. -->
<mujoco model="kpnerf_block">
  <include file="common.xml"/>
  <worldbody>
    <body name="block_target" pos="0.08 0.02 0.025">
      <freejoint name="block_target"/>
      <geom name="block_target" type="box" size="0.025 0.025 0.025" mass="0.1"
            rgba="0.85 0.18 0.15 1" contype="1" conaffinity="3"/>
    </body>
    <body name="block_other" pos="-0.08 -0.02 0.025">
      <freejoint name="block_other"/>
      <geom name="block_other" type="box" size="0.025 0.025 0.025" mass="0.1"
            rgba="0.15 0.35 0.85 1" contype="1" conaffinity="3"/>
    </body>
  </worldbody>
</mujoco>
