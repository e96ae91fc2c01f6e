"""rnfc-cosim: the RNFC controller and its pendulum as FMUs, a co-simulation master, traces and the paper's experiments.

The public API (:func:`simulate`, :func:`load_system`, :func:`run_to_directory`) is the
generic master's, :mod:`cosim.master`; :mod:`cosim.traces` holds the reference traces and
validation, :mod:`cosim.fmus` the FMU build, :mod:`cosim.experiments` the paper's studies.
"""
from ._version import __version__

__all__ = ["__version__", "SystemDescription", "SimulationResult", "load_system", "simulate",
           "run_to_directory"]

_PUBLIC_API = frozenset(__all__) - {"__version__"}


def __getattr__(name: str):
    # The master (numpy, fmpy) is imported on first use, not with the package: the
    # command line's entry point then starts without it and can catch a Ctrl-C that
    # comes while the program is still starting (cosim._entry).
    if name in _PUBLIC_API:
        from . import master

        return getattr(master, name)
    raise AttributeError(f"module 'cosim' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _PUBLIC_API)
