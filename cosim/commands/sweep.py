"""``rnfc-cosim sweep``: a parameter study or Monte Carlo robustness study on Dask.

Runs every co-simulation of a sweep spec (``experiments/robustness.toml`` is the shipped
robustness study; ``robustness.toml`` finds it) on a local cluster of worker processes,
or on an existing Dask cluster with ``--scheduler``, and writes runs.csv, sweep.json,
summary.md and the figures into ``--out``.  Exit status (the contract of every command):
0 when every run has its row (failed runs included: they are results), 1 when the sweep
could not finish or after Ctrl-C (the rows so far are written, sweep.json says partial or
interrupted; continue with ``--resume``), 2 for a malformed spec, bad options or a bad
output path (nothing is run).
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..master.errors import SimulationError
from ._options import worker_count

HELP = "run a parameter study / Monte Carlo robustness study of the closed loop on Dask"

_log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", type=Path, metavar="SPEC.toml",
                        help="the sweep spec (robustness.toml: the shipped robustness study)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder (default: results/sweep-<spec name>)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="address of an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 "
                             "(default: start a local cluster)")
    parser.add_argument("--workers", type=worker_count, default=None, metavar="N",
                        help="worker processes of the local cluster (default: the CPU count)")
    parser.add_argument("--samples", type=worker_count, default=None, metavar="N",
                        help="random draws per grid point, overriding the spec (for a quick look)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in --out: run only the runs runs.csv lacks")
    parser.add_argument("--fmu-dir", type=Path, default=None, metavar="DIR",
                        help="build the project's FMUs here when missing or stale and run those "
                             "(default: build/fmus for the paper's system, as rnfc-cosim paper; "
                             "the FMUs the system description names for any other)")


def main(args: argparse.Namespace) -> int:
    from ..master.errors import UsageError
    from ..sweep import load_sweep_spec, run_sweep
    from ..sweep.engine import default_fmu_dir
    from ._options import prepare_output_dir

    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers applies to the local cluster; an existing cluster (--scheduler) has its own")
    # everything that can be wrong with the command line is found before anything is built or run
    spec = load_sweep_spec(args.spec)  # ConfigError -> exit 2 (cosim.cli)
    if args.samples is not None:
        spec = spec.with_samples(args.samples)
    out = args.out if args.out is not None else Path("results") / f"sweep-{Path(spec.source).stem}"
    fmu_dir = args.fmu_dir if args.fmu_dir is not None else default_fmu_dir(spec)
    if fmu_dir is not None:
        prepare_output_dir(fmu_dir, "--fmu-dir")
    prepare_output_dir(out, "--out")
    try:
        result = run_sweep(spec, out_dir=out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                           fmu_dir=fmu_dir, progress=None, command=["rnfc-cosim", *sys.argv[1:]])
    except (RuntimeError, SimulationError) as exc:
        _log.debug("the sweep failed", exc_info=True)
        print(f"rnfc-cosim sweep: failed: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    counts = result.counts
    tally = (f"{counts['completed']} completed, {counts['failed']} failed, {counts['worker_died']} worker died, "
             f"{counts['error']} error")
    if not result.completed:
        what = "interrupted" if result.status == "interrupted" else "did not finish"
        print(f"rnfc-cosim sweep: {what}; {counts['recorded']} of {counts['planned']} runs written to "
              f"{out / 'runs.csv'} ({tally}), sweep.json says \"{result.status}\"; continue with --resume",
              file=sys.stderr)
        return 1
    figures = sum(1 for role in result.files if role in ("distribution", "worst_case") or role.startswith("scatter"))
    print(f"rnfc-cosim sweep: wrote runs.csv, sweep.json, summary.md and {figures} figures to {out} "
          f"({counts['planned']} runs: {tally}; {result.wall_time:.0f} s)")
    return 0
