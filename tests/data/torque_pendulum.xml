<!--
  Torque-driven double pendulum: a second rig with conventions unlike the rotpend's.

  A direct-drive motor at the shoulder turns the upper link; a geared motor at the elbow (its
  stator on the upper link) turns the lower link. Each motor's driver runs a current loop and
  reports the torque it applies, so the inputs are torques in N m.

  Conventions: both hinges turn about +y in the x-z plane; angle 0 is hanging DOWN, the links
  point along -z; `elbow` is the lower link relative to the upper one. Joint names `shoulder`,
  `elbow`; actuators `shoulder_torque`, `elbow_torque`.

  Values as published by the rig's builder (CAD masses and inertias, link lengths from the
  drawing, damping from a spin-down test). The model has no dry friction and no rotor inertia:
  it is the model a user writes from the data sheet, which the identification then corrects.
-->
<mujoco model="torque_pendulum">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>

  <!--
    RK4 at 1 ms. The motion is slow: the linearized hanging modes are at 5.2 and 11.6 rad/s
    (omega h <= 0.012), so on this smooth model RK4's error is far below the encoder's count
    (1.53 mrad). With dry friction added (frictionloss, a constraint that switches at velocity
    reversals, which makes any integrator first order there) the angle of a 10 s chirp differs
    from a 0.25 ms solution by 0.17 mrad at 1 ms, 0.41 at 2 ms, 0.53 at 4 ms; implicitfast at
    1 ms by 3.3 mrad. 1 ms divides the logger's nominal 5 ms period into five steps, splits its
    shortest interval (1.2 ms) in two, and stays below half of the default constraint time
    constant (solref 0.02 s).
  -->
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 1 0" limited="false"/>
    <geom type="capsule" contype="0" conaffinity="0" group="1"/>
  </default>

  <worldbody>
    <light name="key" pos="0 -1 1" dir="0 1 -1"/>
    <geom name="mount" type="box" size="0.04 0.02 0.04" pos="0 0.05 0" rgba="0.3 0.3 0.3 1"/>
    <body name="upper" pos="0 0 0">
      <!-- upper link with the elbow motor's stator: 0.5 kg, centre of mass 0.19 m below the
           shoulder, 4.2e-3 kg m^2 about the centre of mass (hinge axis y; CAD) -->
      <inertial pos="0 0 -0.19" mass="0.5" diaginertia="0.0042 0.0042 0.0002"/>
      <!-- viscous damping of the shoulder bearing: 0.012 N m s/rad (spin-down test) -->
      <joint name="shoulder" damping="0.012"/>
      <geom name="upper" fromto="0 0 0 0 0 -0.3" size="0.012" rgba="0.2 0.4 0.8 1"/>
      <!-- upper link length 0.3 m: the elbow axis (drawing) -->
      <body name="lower" pos="0 0 -0.3">
        <!-- lower link: 0.3 kg, centre of mass 0.13 m below the elbow, 1.6e-3 kg m^2 about the
             centre of mass (CAD) -->
        <inertial pos="0 0 -0.13" mass="0.3" diaginertia="0.0016 0.0016 0.0001"/>
        <!-- viscous damping of the elbow gearbox: 0.004 N m s/rad (spin-down test) -->
        <joint name="elbow" damping="0.004"/>
        <!-- lower link length 0.25 m: visual only, it does not enter the dynamics -->
        <geom name="lower" fromto="0 -0.025 0 0 -0.025 -0.25" size="0.01" rgba="0.8 0.3 0.2 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- torque sources (current-controlled drivers): torque = ctrl in N m, within the drivers'
         limits of 2.5 N m (shoulder) and 1 N m (elbow) -->
    <motor name="shoulder_torque" joint="shoulder" ctrlrange="-2.5 2.5"/>
    <motor name="elbow_torque" joint="elbow" ctrlrange="-1 1"/>
  </actuator>

  <sensor>
    <!-- 12-bit absolute encoders (4096 counts per turn) on both axes -->
    <jointpos name="q_shoulder" joint="shoulder"/>
    <jointpos name="q_elbow" joint="elbow"/>
    <actuatorfrc name="tau_shoulder" actuator="shoulder_torque"/>
    <actuatorfrc name="tau_elbow" actuator="elbow_torque"/>
  </sensor>

  <keyframe>
    <key name="hanging" qpos="0 0"/>
    <key name="upright" qpos="3.141592653589793 0"/>
  </keyframe>
</mujoco>
