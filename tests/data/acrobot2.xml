<!-- A second rig for the generic column map: a double pendulum with a torque motor at each joint
     (names unlike the rotpend's: hinges q_shoulder, q_elbow; motors tau_shoulder, tau_elbow). -->
<mujoco model="acrobot2">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.0025" integrator="RK4" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="upper">
      <inertial pos="0 0 -0.1" mass="0.3" diaginertia="0.002 0.002 0.002"/>
      <joint name="q_shoulder" type="hinge" axis="0 1 0" damping="0.01"/>
      <body name="lower" pos="0 0 -0.2">
        <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.001"/>
        <joint name="q_elbow" type="hinge" axis="0 1 0" damping="0.005"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau_shoulder" joint="q_shoulder" ctrlrange="-2 2"/>
    <motor name="tau_elbow" joint="q_elbow" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
