"""The PendulumPlant FMU adapter: declares the plant's FMI variables and forwards to ``fmu_src.pendulum``."""
