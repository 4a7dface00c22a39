<!--
  A planar two-legged crawler: the example robot of docs/domains.md ("An example robot").

  A horizontal capsule body with a front and a back leg, each a hip and a knee hinge, all
  turning about the y axis, so the robot moves in the x-z plane only (like the Walker2D:
  slide joints rootx and rootz and a hinge rooty for the body's pitch). It starts with its
  feet 2.5 cm above the floor and falls onto them.

  Actuators are named after their joints, in the order of the action vector and of
  qpos[3:7]. Scenarios (domains/common/scenarios.py) edit this tree with dm_control.mjcf
  before it is compiled: the lock scenario L<j> narrows joint j's range (crawler.py).
-->
<mujoco model="crawler">
  <compiler angle="radian"/>
  <option timestep="0.005" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 1 0" limited="true" damping="0.2" armature="0.01"
           solreflimit="0.01 1"/>
    <geom type="capsule" density="500" friction="1.0 0.1 0.1" condim="3" contype="1"
          conaffinity="0" rgba="0.8 0.6 0.4 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="5"/>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 3" dir="0 0 -1" diffuse="1 1 1"/>
    <geom name="floor" type="plane" size="50 2 0.1" conaffinity="1" rgba="0.8 0.9 0.8 1"/>
    <body name="torso" pos="0 0 0.325">
      <camera name="track" mode="trackcom" pos="0 -1.5 0" xyaxes="1 0 0 0 0 1"/>
      <joint name="rootx" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false" damping="0" armature="0"
             ref="0.325"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" damping="0" armature="0"/>
      <geom name="torso" fromto="-0.25 0 0 0.25 0 0" size="0.05"/>
      <!-- front leg: j0 hip, j1 knee -->
      <body name="front_thigh" pos="0.25 0 0">
        <joint name="front_hip" range="-1.0 1.0"/>
        <geom name="front_thigh" fromto="0 0 0 0 0 -0.15" size="0.03"/>
        <body name="front_shin" pos="0 0 -0.15">
          <joint name="front_knee" range="-1.2 1.2"/>
          <geom name="front_foot" fromto="0 0 0 0 0 -0.125" size="0.025" friction="1.5 0.1 0.1"/>
        </body>
      </body>
      <!-- back leg: j2 hip, j3 knee -->
      <body name="back_thigh" pos="-0.25 0 0">
        <joint name="back_hip" range="-1.0 1.0"/>
        <geom name="back_thigh" fromto="0 0 0 0 0 -0.15" size="0.03" rgba="0.7 0.3 0.6 1"/>
        <body name="back_shin" pos="0 0 -0.15">
          <joint name="back_knee" range="-1.2 1.2"/>
          <geom name="back_foot" fromto="0 0 0 0 0 -0.125" size="0.025" friction="1.5 0.1 0.1"
                rgba="0.7 0.3 0.6 1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="front_hip" joint="front_hip"/>
    <motor name="front_knee" joint="front_knee"/>
    <motor name="back_hip" joint="back_hip"/>
    <motor name="back_knee" joint="back_knee"/>
  </actuator>
</mujoco>
