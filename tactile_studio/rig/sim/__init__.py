"""The simulated rig: MuJoCo physics, tasks and the GelSight optical model."""
