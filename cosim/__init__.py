"""rnfc-cosim: an fmpy-based co-simulation master, validation and the paper's experiments."""
from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("rnfc-cosim")
except _metadata.PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0+unknown"
