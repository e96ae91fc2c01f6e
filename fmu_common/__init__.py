"""The FMI base that both FMU adapters share (bundled into each FMU by the build under its per-hash name)."""
