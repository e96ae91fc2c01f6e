"""The RNFCController FMU adapter: declares the controller's FMI variables and forwards to ``fmu_src.rnfc``."""
