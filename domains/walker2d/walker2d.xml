<!--
  Walker2D of the MMPRL paper (Kume et al., Sec. III-A-2): the physics of Gymnasium's
  Walker2d-v5 (timestep 0.002 s, RK4, gear 100, control range [-1, 1], torso capsule of
  radius 0.05 from z 1.05 to 1.45, both feet friction 1.9), written for dm_control.

  Lengths and positions keep the exact float literals of the Walker2d-v5 model (they come
  from the original coordinate="global" model, hence 0.19999999999999996 and friends):
  a one-ulp change in a length is enough to make a 200-step trajectory drift away from
  Gymnasium's, and tests/test_walker2d.py compares the two.

  Differences from walker2d_v5.xml, none of them physical:
    - actuators are named after their joints (j0..j5 of the paper's figure, in this order);
    - a few visual-only names (materials, camera).
  Scenarios (L<j>, H<l>, S<d>) edit this tree with dm_control.mjcf before compiling
  (domains/walker2d/model.py).
-->
<mujoco model="walker2d">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.002" gravity="0 0 -9.81"/>
  <default>
    <joint armature="0.01" damping=".1" limited="true"/>
    <geom conaffinity="0" condim="3" contype="1" density="1000" friction=".7 .1 .1"
          rgba="0.8 0.6 .4 1"/>
  </default>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1=".4 .5 .6" rgb2="0 0 0" width="100"
             height="100"/>
    <texture builtin="checker" height="100" name="texplane" rgb1="0 0 0" rgb2="0.8 0.8 0.8"
             type="2d" width="100"/>
    <material name="MatPlane" reflectance="0.5" shininess="1" specular="1" texrepeat="60 60"
              texture="texplane"/>
  </asset>
  <worldbody>
    <light cutoff="100" diffuse="1 1 1" dir="-0 0 -1.3" directional="true" exponent="1"
           pos="0 0 1.3" specular=".1 .1 .1"/>
    <geom conaffinity="1" condim="3" name="floor" pos="0 0 0" rgba="0.8 0.9 0.8 1"
          size="40 40 40" type="plane" material="MatPlane"/>
    <body name="torso" pos="0 0 1.25">
      <camera name="track" mode="trackcom" pos="0 -3 -0.25" xyaxes="1 0 0 0 0 1"/>
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="rootx"
             pos="0 0 -1.25" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="rootz"
             pos="0 0 -1.25" ref="1.25" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="rooty" pos="0 0 0"
             stiffness="0" type="hinge"/>
      <!-- the "head" of the paper's H<l> scenarios -->
      <geom friction="0.9" name="torso_geom" size="0.050000000000000003 0.19999999999999996"
            type="capsule"/>
      <!-- right leg: j0 thigh, j1 leg (knee), j2 foot (ankle) -->
      <body name="thigh" pos="0 0 -0.19999999999999996">
        <joint axis="0 -1 0" name="thigh_joint" pos="0 0 0" range="-150 0" type="hinge"/>
        <geom friction="0.9" pos="0 0 -0.22500000000000009" name="thigh_geom"
              size="0.050000000000000003 0.22500000000000003" type="capsule"/>
        <body name="leg" pos="0 0 -0.70000000000000007">
          <joint axis="0 -1 0" name="leg_joint" pos="0 0 0.25" range="-150 0" type="hinge"/>
          <geom friction="0.9" name="leg_geom" size="0.040000000000000001 0.25"
                type="capsule"/>
          <body name="foot" pos="0.20000000000000001 0 -0.34999999999999998">
            <joint axis="0 -1 0" name="foot_joint" pos="-0.20000000000000001 0 0.10000000000000001"
                   range="-45 45" type="hinge"/>
            <geom friction="1.9" pos="-0.10000000000000001 0 0.10000000000000001"
                  quat="0.70710678118654757 0 -0.70710678118654746 0" name="foot_geom"
                  size="0.059999999999999998 0.10000000000000001" type="capsule"/>
          </body>
        </body>
      </body>
      <!-- left leg: j3 thigh, j4 leg (knee), j5 foot (ankle) -->
      <body name="thigh_left" pos="0 0 -0.19999999999999996">
        <joint axis="0 -1 0" name="thigh_left_joint" pos="0 0 0" range="-150 0" type="hinge"/>
        <geom friction="0.9" name="thigh_left_geom" rgba=".7 .3 .6 1"
              size="0.050000000000000003 0.22500000000000003" pos="0 0 -0.22500000000000009"
              type="capsule"/>
        <body name="leg_left" pos="0 0 -0.70000000000000007">
          <joint axis="0 -1 0" name="leg_left_joint" pos="0 0 0.25" range="-150 0"
                 type="hinge"/>
          <geom friction="0.9" name="leg_left_geom" rgba=".7 .3 .6 1"
                size="0.040000000000000001 0.25" type="capsule"/>
          <body name="foot_left" pos="0.20000000000000001 0 -0.34999999999999998">
            <joint axis="0 -1 0" name="foot_left_joint"
                   pos="-0.20000000000000001 0 0.10000000000000001" range="-45 45"
                   type="hinge"/>
            <geom friction="1.9" name="foot_left_geom" rgba=".7 .3 .6 1"
                  size="0.059999999999999998 0.10000000000000001"
                  pos="-0.10000000000000001 0 0.10000000000000001" type="capsule"
                  quat="0.70710678118654757 0 -0.70710678118654746 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="thigh_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="thigh_joint"/>
    <motor name="leg_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="leg_joint"/>
    <motor name="foot_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="foot_joint"/>
    <motor name="thigh_left_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="thigh_left_joint"/>
    <motor name="leg_left_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="leg_left_joint"/>
    <motor name="foot_left_joint" ctrllimited="true" ctrlrange="-1.0 1.0" gear="100"
           joint="foot_left_joint"/>
  </actuator>
</mujoco>
