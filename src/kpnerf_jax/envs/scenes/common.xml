<!-- Shared by block.xml and door.xml: physics options, look, the tabletop, the light, the
     cameras and the robot (a gravity-compensated end effector on three position-controlled
     slide joints, with an arm link reaching up out of the workspace). Primitives only, so the
     scenes run in MJX's JAX backend and render through mjx.ray.

     Collision bits: table contype=1 conaffinity=1; movable objects contype=1 conaffinity=3
     (or 0/2 for the door); the finger contype=2 conaffinity=2. So the finger touches the
     objects but never the table, and the objects rest on the table. -->
<mujoco>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="20" ls_iterations="10"
          cone="pyramidal" jacobian="dense"/>
  <visual>
    <global offwidth="512" offheight="512" fovy="45"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.0 0.0 0.0" specular="0 0 0"/>
    <map znear="0.01" zfar="20"/>
    <quality shadowsize="0"/>
  </visual>
  <asset>
    <!-- mjx.ray indexes mat_rgba, which must have at least one row. -->
    <material name="plain" rgba="1 1 1 1" specular="0" shininess="0" reflectance="0"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0" condim="3" friction="0.4 0.005 0.0001" solref="0.01 1"/>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 3" dir="-0.3 0.4 -1" diffuse="0.65 0.65 0.65"
           specular="0 0 0" castshadow="false"/>
    <geom name="table" type="plane" size="0.45 0.45 0.02" rgba="0.62 0.55 0.45 1"
          contype="1" conaffinity="1"/>
    <!-- Sees the whole workspace: 0.71 m from (0, 0, 0.05), 39 degrees below horizontal. -->
    <camera name="fixed" pos="0 -0.55 0.5" xyaxes="1 0 0 0 0.633238 0.773957" fovy="45"/>
    <!-- Pose set per frame by kpnerf_jax.envs.camera.sample_moving_pose. -->
    <camera name="moving" pos="0.9 0 0.55" xyaxes="0 1 0 -0.5 0 0.866025" fovy="45"/>
    <body name="hand" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="1"/>
      <joint name="hand_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="1"/>
      <joint name="hand_z" type="slide" axis="0 0 1" range="0 0.4" damping="1"/>
      <!-- Finger tip at the body origin: qpos of the slide joints is the fingertip position. -->
      <geom name="finger" type="capsule" fromto="0 0 0.012 0 0 0.07" size="0.012" mass="0.1"
            rgba="0.15 0.15 0.15 1" contype="2" conaffinity="2"/>
      <geom name="hand" type="box" pos="0 0 0.09" size="0.045 0.03 0.02" mass="0.4"
            rgba="0.85 0.85 0.8 1"/>
      <geom name="arm" type="capsule" fromto="0 0 0.11 0 0 0.7" size="0.022" mass="0.5"
            rgba="0.55 0.6 0.7 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="800" kv="60" ctrlrange="-0.3 0.3"/>
    <position name="hand_y" joint="hand_y" kp="800" kv="60" ctrlrange="-0.3 0.3"/>
    <position name="hand_z" joint="hand_z" kp="800" kv="60" ctrlrange="0 0.4"/>
  </actuator>
</mujoco>
