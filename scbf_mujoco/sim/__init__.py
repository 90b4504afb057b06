"""The simulated world: the MJCF robot among cylinder obstacles (MjSpec), the Gymnasium env,
the reference trajectory, geometry helpers and the off-screen renderer."""
