"""Parameter studies and Monte Carlo robustness studies of the closed loop, run on Dask.

>>> from cosim.sweep import run_sweep                                     # doctest: +SKIP
>>> result = run_sweep("robustness.toml", out_dir="results/robustness", samples=10)  # doctest: +SKIP
>>> result.counts["completed"]                                           # doctest: +SKIP

* :mod:`cosim.sweep.spec`: the TOML spec, its checks, and the draws from (seed, run);
* :mod:`cosim.sweep.worker`: one run on a worker (FMU cache by sha256, metrics);
* :mod:`cosim.sweep.engine`: the Dask engine, resume and interruption;
* :mod:`cosim.sweep.output`: runs.csv, summary.md and the figures.
"""
from .engine import SweepResult, run_sweep, sweep_system
from .spec import SweepSpec, draw_random_values, find_sweep_spec, load_sweep_spec, sweep_spec_from_dict

__all__ = ["SweepResult", "SweepSpec", "run_sweep", "sweep_system", "load_sweep_spec", "sweep_spec_from_dict",
           "find_sweep_spec", "draw_random_values"]
