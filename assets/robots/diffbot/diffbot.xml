<!--
  diffbot: a differential-drive ground robot for the relaynet patrol simulator.

  Two driven wheels on hinges (velocity actuators) under the centre of mass, and two
  frictionless ball casters, front and rear, 4 mm off the ground: the wheels carry the
  weight and the casters only catch pitch, so hard braking cannot tip the robot over its
  axle (with a single rear caster, a wheel lock-up at 1 m/s flipped it). The body frame
  sits at axle height, midway between the wheels; +x is forward. As written here the robot is a *relay* (blue, with a radio mast);
  sim/world/scene.py repaints it red and removes the mast for *task* robots.

  Tuning (see README.md): armature on the wheel hinges with kv 10 / force 20 Nm is what
  tracks yaw without spinning out at 5 m/s; the ball caster tips in tight fast turns, so
  the drive controller caps lateral acceleration (v * omega <= 2 m/s^2).
-->
<mujoco model="diffbot">
  <compiler angle="radian" autolimits="true"/>

  <option integrator="implicitfast" timestep="0.01"/>

  <default>
    <default class="diffbot">
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
      </default>
      <default class="collision">
        <geom group="3" friction="1.0 0.005 0.0001"/>
        <default class="caster">
          <geom type="sphere" size="0.06" condim="1" friction="0 0 0" priority="1"/>
        </default>
      </default>
      <default class="wheel">
        <joint type="hinge" axis="0 1 0" armature="0.1" damping="0.05"/>
        <geom type="sphere" size="0.15" group="3"
              friction="1.0 0.005 0.0001" condim="3"/>
        <velocity kv="10" forcerange="-20 20" ctrlrange="-45 45"/>
        <default class="wheel_visual">
          <geom contype="0" conaffinity="0" group="2" density="0" material="tyre"/>
        </default>
      </default>
    </default>
  </default>

  <asset>
    <material name="relay_paint" rgba="0.15 0.35 0.85 1"/>
    <material name="task_paint" rgba="0.85 0.15 0.12 1"/>
    <material name="tyre" rgba="0.08 0.08 0.08 1"/>
    <material name="hub" rgba="0.7 0.7 0.7 1"/>
    <material name="mast" rgba="0.8 0.8 0.8 1"/>
    <material name="antenna" rgba="0.2 0.85 0.3 1"/>
  </asset>

  <worldbody>
    <body name="base" pos="0 0 0.15" childclass="diffbot">
      <freejoint name="root"/>
      <!-- explicit inertia: 20 kg chassis, centre of mass above the axle -->
      <inertial pos="0 0 0.1" mass="20" diaginertia="0.55 0.9 1.2"/>
      <geom name="chassis" class="visual" type="box" pos="0 0 0.1" size="0.4 0.25 0.1"
            material="relay_paint"/>
      <geom name="chassis_collision" class="collision" type="box" pos="0 0 0.1"
            size="0.4 0.25 0.1"/>
      <geom name="bumper" class="visual" type="box" pos="0.42 0 0.05" size="0.03 0.25 0.05"
            material="hub"/>
      <geom name="mast" class="visual" type="cylinder" fromto="-0.25 0 0.2 -0.25 0 1.4"
            size="0.03" material="mast"/>
      <geom name="antenna" class="visual" type="sphere" pos="-0.25 0 1.45" size="0.1"
            material="antenna"/>
      <geom name="front_caster" class="caster" pos="0.32 0 -0.086"/>
      <geom name="rear_caster" class="caster" pos="-0.32 0 -0.086"/>
      <geom class="visual" type="sphere" pos="0.32 0 -0.086" size="0.06" material="hub"/>
      <geom class="visual" type="sphere" pos="-0.32 0 -0.086" size="0.06" material="hub"/>
      <site name="imu" pos="0 0 0.1"/>
      <body name="left_wheel" pos="0 0.35 0">
        <inertial pos="0 0 0" mass="1.5" diaginertia="0.0089 0.0169 0.0089"/>
        <joint name="left_wheel" class="wheel"/>
        <geom name="left_wheel" class="wheel"/>
        <geom class="wheel_visual" type="cylinder" size="0.15 0.04" euler="1.5707963 0 0"/>
        <geom class="visual" type="box" size="0.1 0.042 0.02" material="hub"/>
      </body>
      <body name="right_wheel" pos="0 -0.35 0">
        <inertial pos="0 0 0" mass="1.5" diaginertia="0.0089 0.0169 0.0089"/>
        <joint name="right_wheel" class="wheel"/>
        <geom name="right_wheel" class="wheel"/>
        <geom class="wheel_visual" type="cylinder" size="0.15 0.04" euler="1.5707963 0 0"/>
        <geom class="visual" type="box" size="0.1 0.042 0.02" material="hub"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left_wheel" class="wheel" joint="left_wheel"/>
    <velocity name="right_wheel" class="wheel" joint="right_wheel"/>
  </actuator>
</mujoco>
