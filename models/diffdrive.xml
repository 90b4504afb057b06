<!-- Differential-drive robot for scbf-mujoco.
     The code reads the wheel radius (geom "left_wheel" size[0]), the track width
     (distance between the wheel bodies) and the footprint radius (geom "chassis")
     from this file; nothing of it is duplicated in Python.
     Obstacles are added per scenario by scbf_mujoco.world with MjSpec. -->
<mujoco model="diffdrive">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="1920" offheight="1080"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.92 0.92 0.92" rgb2="0.84 0.84 0.84" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 6" dir="0 0 -1" directional="true" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" friction="1.0 0.005 0.0001"/>
    <body name="chassis" pos="0 0 0.05">
      <freejoint name="root"/>
      <!-- Footprint: a cylinder enclosing the wheels, so the robot's collision shape is a disc;
           a smooth bumper (low friction, priority over the obstacle's) slides along obstacles. -->
      <geom name="chassis" type="cylinder" size="0.15 0.04" pos="0 0 0.03" mass="0.4" friction="0.2 0.005 0.0001" priority="2" rgba="0.15 0.35 0.8 1"/>
      <!-- The battery is the heavy part and sits low, just behind the axle: a low centre of
           mass keeps the load on the drive wheels when the robot accelerates. -->
      <geom name="battery" type="box" size="0.06 0.08 0.012" pos="-0.012 0 -0.02" mass="1.6" rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0"/>
      <geom name="heading_mark" type="box" size="0.06 0.015 0.005" pos="0.07 0 0.075" mass="0" rgba="1 0.85 0.1 1" contype="0" conaffinity="0"/>
      <!-- Frictionless casters (condim 1). The centre of mass sits just behind the axle, so the
           rear caster carries about a tenth of the weight and the drive wheels the rest; the
           front caster is 1 mm up and only touches when the robot pitches forward. -->
      <geom name="caster_front" type="sphere" size="0.02" pos="0.13 0 -0.029" mass="0.01" condim="1" priority="1" rgba="0.3 0.3 0.3 1"/>
      <geom name="caster_rear" type="sphere" size="0.02" pos="-0.13 0 -0.03" mass="0.01" condim="1" priority="1" rgba="0.3 0.3 0.3 1"/>
      <body name="left_wheel" pos="0 0.1 0">
        <joint name="left_wheel" type="hinge" axis="0 1 0" armature="0.002" damping="0.0001"/>
        <!-- Collision: a sphere of the wheel radius touches the floor in one point, so the
             rolling kinematics are exact; the tyre below is only drawn. -->
        <geom name="left_wheel" type="sphere" size="0.05" mass="0.15" rgba="0.1 0.1 0.1 0" group="3"/>
        <geom name="left_tyre" type="cylinder" size="0.05 0.012" zaxis="0 1 0" mass="0" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
      </body>
      <body name="right_wheel" pos="0 -0.1 0">
        <joint name="right_wheel" type="hinge" axis="0 1 0" armature="0.002" damping="0.0001"/>
        <!-- Collision: a sphere of the wheel radius touches the floor in one point, so the
             rolling kinematics are exact; the tyre below is only drawn. -->
        <geom name="right_wheel" type="sphere" size="0.05" mass="0.15" rgba="0.1 0.1 0.1 0" group="3"/>
        <geom name="right_tyre" type="cylinder" size="0.05 0.012" zaxis="0 1 0" mass="0" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- Wheel speed servos (rad/s); forcerange is the motor torque limit that bounds what is physically possible. -->
    <velocity name="left_wheel" joint="left_wheel" kv="2.0" ctrlrange="-40 40" forcerange="-3 3"/>
    <velocity name="right_wheel" joint="right_wheel" kv="2.0" ctrlrange="-40 40" forcerange="-3 3"/>
  </actuator>
</mujoco>
