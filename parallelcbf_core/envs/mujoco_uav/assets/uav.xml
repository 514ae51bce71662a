<!--
  ParallelCBF quadrotor arena: one small X-configuration quadrotor (0.5 kg) flying on four rotor
  thrust actuators in a 6 m x 6 m x 3 m walled arena, with six pillar slots and three sphere
  slots. Obstacles are mocap bodies: the env moves them into place per episode (unused slots are
  parked outside the arena) and resizes their geoms per simulation. Rotors: at most 3 N each
  (thrust-to-weight 2.45), with a 20 ms first-order motor lag; 10 ms timestep, 5 per env step.

  Collision filter: only the drone's geoms (contype 1) collide, with anything (conaffinity 1);
  arena and obstacle geoms (contype 0) never collide with each other.
  Every contact therefore involves the drone. Two contact sensors (data="found", computed at the
  position stage) count the drone's contacts with the floor and with the walls and ceiling; the
  rest of ncon are contacts with obstacles. They are the env's ground truth for collisions.
-->
<mujoco model="parallelcbf_uav">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 -9.81" density="0" viscosity="0"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.22 0.25 0.28" rgb2="0.30 0.33 0.36"
             width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="6 6"/>
    <material name="wall" rgba="0.6 0.7 0.9 0.06"/>
    <material name="pillar" rgba="0.85 0.45 0.25 1"/>
    <material name="sphere" rgba="0.85 0.2 0.3 1"/>
    <material name="frame" rgba="0.9 0.9 0.2 1"/>
    <material name="rotor" rgba="0.3 0.6 0.9 0.7"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="1" condim="3" friction="0.8 0.005 0.0001"/>
    <default class="drone">
      <geom contype="1" conaffinity="1" material="frame"/>
    </default>
    <default class="pillar">
      <geom type="cylinder" size="0.3 1.5" material="pillar"/>
    </default>
    <default class="sphere">
      <geom type="sphere" size="0.2" material="sphere"/>
    </default>
    <default class="rotor">
      <general dyntype="filter" dynprm="0.02" gaintype="fixed" gainprm="1" ctrlrange="0 3.0"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 2.9" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <camera name="overview" pos="0 -6.6 5.6" xyaxes="1 0 0 0 0.66 0.75"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="grid"/>

    <body name="arena">
      <geom name="wall_px" type="box" pos="3.05 0 1.5" size="0.05 3.1 1.5" material="wall"/>
      <geom name="wall_nx" type="box" pos="-3.05 0 1.5" size="0.05 3.1 1.5" material="wall"/>
      <geom name="wall_py" type="box" pos="0 3.05 1.5" size="3.1 0.05 1.5" material="wall"/>
      <geom name="wall_ny" type="box" pos="0 -3.05 1.5" size="3.1 0.05 1.5" material="wall"/>
      <geom name="ceiling" type="box" pos="0 0 3.05" size="3.1 3.1 0.05" material="wall"/>
    </body>

    <body name="drone" pos="0 0 1">
      <freejoint name="drone"/>
      <camera name="chase" mode="trackcom" pos="0 -1.2 0.8" xyaxes="1 0 0 0 0.55 0.83"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="1.0e-3 1.0e-3 1.8e-3"/>
      <geom name="core" class="drone" type="box" size="0.04 0.04 0.015"/>
      <geom name="arm_a" class="drone" type="capsule" size="0.008"
            fromto="-0.06 -0.06 0.005 0.06 0.06 0.005"/>
      <geom name="arm_b" class="drone" type="capsule" size="0.008"
            fromto="-0.06 0.06 0.005 0.06 -0.06 0.005"/>
      <geom name="rotor0" class="drone" type="cylinder" size="0.04 0.005" pos="0.06 0.06 0.02"
            material="rotor"/>
      <geom name="rotor1" class="drone" type="cylinder" size="0.04 0.005" pos="-0.06 0.06 0.02"
            material="rotor"/>
      <geom name="rotor2" class="drone" type="cylinder" size="0.04 0.005" pos="-0.06 -0.06 0.02"
            material="rotor"/>
      <geom name="rotor3" class="drone" type="cylinder" size="0.04 0.005" pos="0.06 -0.06 0.02"
            material="rotor"/>
      <site name="rotor0" pos="0.06 0.06 0.02"/>
      <site name="rotor1" pos="-0.06 0.06 0.02"/>
      <site name="rotor2" pos="-0.06 -0.06 0.02"/>
      <site name="rotor3" pos="0.06 -0.06 0.02"/>
    </body>

    <body name="pillar0" mocap="true" pos="20 0 1.5"><geom name="pillar0" class="pillar"/></body>
    <body name="pillar1" mocap="true" pos="22 0 1.5"><geom name="pillar1" class="pillar"/></body>
    <body name="pillar2" mocap="true" pos="24 0 1.5"><geom name="pillar2" class="pillar"/></body>
    <body name="pillar3" mocap="true" pos="26 0 1.5"><geom name="pillar3" class="pillar"/></body>
    <body name="pillar4" mocap="true" pos="28 0 1.5"><geom name="pillar4" class="pillar"/></body>
    <body name="pillar5" mocap="true" pos="30 0 1.5"><geom name="pillar5" class="pillar"/></body>
    <body name="sphere0" mocap="true" pos="20 5 1.5"><geom name="sphere0" class="sphere"/></body>
    <body name="sphere1" mocap="true" pos="22 5 1.5"><geom name="sphere1" class="sphere"/></body>
    <body name="sphere2" mocap="true" pos="24 5 1.5"><geom name="sphere2" class="sphere"/></body>
  </worldbody>

  <!-- Rotor i pushes along the body z axis at its site; the yaw reaction torque alternates. -->
  <actuator>
    <general name="rotor0" class="rotor" site="rotor0" gear="0 0 1 0 0 -0.02"/>
    <general name="rotor1" class="rotor" site="rotor1" gear="0 0 1 0 0 0.02"/>
    <general name="rotor2" class="rotor" site="rotor2" gear="0 0 1 0 0 -0.02"/>
    <general name="rotor3" class="rotor" site="rotor3" gear="0 0 1 0 0 0.02"/>
  </actuator>

  <sensor>
    <contact name="floor" body1="drone" geom2="floor" data="found"/>
    <contact name="arena" body1="drone" body2="arena" data="found"/>
  </sensor>
</mujoco>
