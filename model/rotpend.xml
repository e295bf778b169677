<!--
  Rotational double pendulum (SC42045 lab rig): a motor drives link 1, link 2 swings freely on link 1.

  Conventions (docs/twin.md): theta1 is link 1 from the upward vertical, theta2 is link 2 relative
  to link 1, theta = 0 is up. Both hinges turn about -y in the x-z plane, so the centre of mass of
  link 1 sits at (-c1 sin theta1, c1 cos theta1). State x = (dtheta1, dtheta2, theta1, theta2, T).

  Identified values come from the seed report, Table 4 ("Estimated"). Only the combinations
  P1 = m1 c1^2 + m2 l1^2 + I1, P2 = m2 c2^2 + I2, P3 = m2 l1 c2, g1 = (m1 c1 + m2 l1) g, g2 = m2 c2 g,
  b1, b2, km, tau_e enter the dynamics: l2 (the visual length of link 2) does not, and how a link's
  (m, c, I) split cannot be told from angle data.
-->
<mujoco model="rotpend">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>

  <!--
    Timestep and integrator: RK4 at 2.5 ms, two steps per 5 ms control period. Chosen from a
    convergence study against a DOP853 solution of the analytic model on a chirp run: RK4 is
    fourth order and at 2.5 ms keeps the angle error far below one ADC count, where implicitfast is
    first order; RK4's discrete map moves the fast mode (b1 over the link-1 inertia) by its own
    amplification error, which the 5 ms sampling cannot resolve. `rotpend crosscheck` prints the
    convergence table and the moved pole; docs/benchmarks.md has the measured speed.
    The motor uses dyntype "filter" so RK4 integrates its state to 4th order too ("filterexact"
    under RK4 lags the filter state by half a step, a first-order error).
  -->
  <!-- No geom collides (contype = conaffinity = 0): collision detection is switched off, which
       saves time on every step (the backlash gap is a joint limit, not a contact). -->
  <option timestep="0.0025" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 -1 0" limited="false"/>
    <geom type="capsule" contype="0" conaffinity="0" group="1"/>
  </default>

  <worldbody>
    <light name="key" pos="0 -1 1" dir="0 1 -1"/>
    <geom name="base" type="box" size="0.03 0.03 0.08" pos="0 0.06 -0.08" rgba="0.3 0.3 0.3 1"/>
    <body name="link1" pos="0 0 0">
      <!-- link 1: m1 = 0.2 kg, c1 = 0.01 m, I1 = 0.01076 kg m^2 about the COM (Table 4).
           Only the hinge-axis (y) moment enters the planar dynamics; x and z equal it. -->
      <inertial pos="0 0 0.01" mass="0.2" diaginertia="0.01076 0.01076 0.01076"/>
      <!-- b1 = 5.33518 N m s/rad, motor-side viscous damping (Table 4, printed as kg/s) -->
      <joint name="theta1" damping="5.33518"/>
      <geom name="link1" fromto="0 0 0 0 0 0.0897" size="0.008" rgba="0.2 0.4 0.8 1"/>
      <!-- l1 = 0.0897 m, link-2 hinge on link 1 (Table 4) -->
      <body name="link2" pos="0 0 0.0897">
        <!-- link 2: m2 = 0.087972 kg, c2 = 0.07 m, I2 = 0.0001 kg m^2 about the COM (Table 4) -->
        <inertial pos="0 0 0.07" mass="0.087972" diaginertia="0.0001 0.0001 0.0001"/>
        <!-- b2 = 4e-5 N m s/rad, viscous damping between the links (Table 4) -->
        <joint name="theta2" damping="4e-05"/>
        <!-- l2 = 0.1 m: visual only, it does not enter the dynamics -->
        <geom name="link2" fromto="0 -0.012 0 0 -0.012 0.1" size="0.006" rgba="0.8 0.3 0.2 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- First-order motor T' = (km u - T) / tau_e with |u| <= 1: the filter state is the lagged
         command, the torque is km times it. Swappable: a <dcmotor> with back-EMF is the variant. km = 39.2954 N m per unit command, tau_e = 0.01 s
         (Table 4). -->
    <general name="motor" joint="theta1" dyntype="filter" dynprm="0.01" gainprm="39.2954"
             biastype="none" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>

  <sensor>
    <jointpos name="theta1" joint="theta1"/>
    <jointpos name="theta2" joint="theta2"/>
    <jointvel name="dtheta1" joint="theta1"/>
    <jointvel name="dtheta2" joint="theta2"/>
    <actuatorfrc name="motor_torque" actuator="motor"/>
  </sensor>

  <custom>
    <!-- Angle sensors (seed 2.2): v = gamma0 + gamma1 theta wrapped into [0, vmax] V, clamped in a
         dead zone [lo, hi] of the wrapped angle in [0, 2 pi). gamma1 = vmax / (2 pi) so one turn
         spans the range; gamma0 puts the voltage wrap at the top of the dead zone (0.58 pi).
         noise: standard deviation in V; bits: ADC resolution over [0, vmax]. -->
    <numeric name="sensor_theta1_gamma" data="3.479 0.779859"/>
    <numeric name="sensor_theta2_gamma" data="3.479 0.779859"/>
    <numeric name="sensor_theta1_deadzone" data="1.476549 1.822123"/>
    <numeric name="sensor_theta2_deadzone" data="1.476549 1.822123"/>
    <numeric name="sensor_vmax" data="4.9"/>
    <numeric name="sensor_noise" data="0.001"/>
    <numeric name="sensor_bits" data="12"/>
    <!-- Plausible sizes "lo hi" of the effects this rig may lack (twin.effects), stated here where
         the ranges derived from the rig's scales do not fit it: link 1 carries the motor's brush and
         bearing friction and rotor (far above link 1's own gravity torque and inertia would
         suggest), link 2 turns on a small ball bearing. Dry and static friction in N m, quadratic
         drag in N m s^2/rad^2, armature in kg m^2. -->
    <numeric name="effect_typical_dry_friction_theta1" data="0.01 0.5"/>
    <numeric name="effect_typical_dry_friction_theta2" data="1e-4 3e-3"/>
    <numeric name="effect_typical_static_friction_theta1" data="0.01 0.5"/>
    <numeric name="effect_typical_static_friction_theta2" data="1e-4 3e-3"/>
    <numeric name="effect_typical_quadratic_drag_theta1" data="1e-5 1e-3"/>
    <numeric name="effect_typical_quadratic_drag_theta2" data="1e-6 1e-4"/>
    <numeric name="effect_typical_armature_theta1" data="1e-4 5e-3"/>
    <numeric name="effect_typical_armature_theta2" data="1e-6 1e-4"/>
  </custom>

  <keyframe>
    <key name="up_up" qpos="0 0"/>
    <key name="up_down" qpos="0 -3.141592653589793"/>
    <key name="down_up" qpos="-3.141592653589793 -3.141592653589793"/>
    <key name="down_down" qpos="-3.141592653589793 0"/>
  </keyframe>
</mujoco>
