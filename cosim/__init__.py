"""rnfc-cosim: an fmpy-based co-simulation master, validation and the paper's experiments."""
from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("rnfc-cosim")
except _metadata.PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0+unknown"

from .system import SystemDescription, load_system  # noqa: E402  (public API)
from .api import run_to_directory, simulate  # noqa: E402
from .results import SimulationResult  # noqa: E402

__all__ = ["__version__", "SystemDescription", "SimulationResult", "load_system", "simulate",
           "run_to_directory"]
