"""The plain-Python models: the pendulum, the fuzzy system, the RNFC controller and reference trajectories (numpy/scipy only, no FMI)."""
