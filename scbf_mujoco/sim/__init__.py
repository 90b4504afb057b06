"""The simulated world: the MJCF robot among cylinder obstacles (MjSpec), the Gymnasium env,
geometry helpers (angles, frames) and the off-screen renderer."""
