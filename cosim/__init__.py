"""rnfc-cosim: the RNFC controller and its pendulum as FMUs, a co-simulation master, traces and the paper's experiments.

The public API (:func:`simulate`, :func:`load_system`, :func:`run_to_directory`) is the
generic master's, :mod:`cosim.master`; :mod:`cosim.traces` holds the reference traces and
validation, :mod:`cosim.fmus` the FMU build, :mod:`cosim.experiments` the paper's studies.
"""
from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("rnfc-cosim")
except _metadata.PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0+unknown"

from .master import SystemDescription, SimulationResult, load_system, run_to_directory, simulate  # noqa: E402

__all__ = ["__version__", "SystemDescription", "SimulationResult", "load_system", "simulate",
           "run_to_directory"]
