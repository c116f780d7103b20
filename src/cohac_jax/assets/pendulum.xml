<!-- HAC's pendulum as SPEC section 2 gives it: a 1 kg point mass on a massless 0.5 m pole, hinge
     damping 0.1, Euler integration at 0.002 s. Used by the tests to check the JAX pendulum. -->
<mujoco model="hac_pendulum">
  <option timestep="0.002" gravity="0 0 -9.81" integrator="Euler"/>
  <worldbody>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.1" limited="false"/>
      <inertial pos="0 0 0.5" mass="1" diaginertia="1e-12 1e-12 1e-12"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.02" mass="0" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="true" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
