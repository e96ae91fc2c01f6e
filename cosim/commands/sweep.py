"""``rnfc-cosim sweep``: a parameter study or Monte Carlo robustness study on Dask.

Runs every co-simulation of a sweep spec (``experiments/robustness.toml`` is the shipped
robustness study; ``robustness.toml`` finds it) on a local cluster of worker processes,
or on an existing Dask cluster with ``--scheduler``, and writes runs.csv, sweep.json,
summary.md and the figures into ``--out``.  Exit status: 0 when every run has its row
(failed runs included: they are results), 1 when the sweep could not finish (the rows
so far are written and sweep.json says partial), 130 after Ctrl-C (likewise; continue
with ``--resume``), 2 for a malformed spec or bad options.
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
                             "(default: the FMUs the system description names)")


def main(args: argparse.Namespace) -> int:
    from ..master.errors import UsageError
    from ..sweep import run_sweep

    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers applies to the local cluster; an existing cluster (--scheduler) has its own")
    out = args.out if args.out is not None else Path("results") / f"sweep-{Path(args.spec).stem}"
    try:
        result = run_sweep(args.spec, out_dir=out, scheduler=args.scheduler, workers=args.workers,
                           samples=args.samples, resume=args.resume, fmu_dir=args.fmu_dir, progress=None,
                           command=["rnfc-cosim", *sys.argv[1:]])
    except (OSError, RuntimeError, SimulationError) as exc:
        _log.error("the sweep failed: %s", exc)
        return 1
    counts = result.counts
    print(f"{counts['recorded']} of {counts['planned']} runs recorded ({counts['completed']} completed, "
          f"{counts['failed']} failed, {counts['worker_died']} worker died, {counts['error']} error) "
          f"in {result.wall_time:.1f} s", file=sys.stderr)
    if result.status == "interrupted":
        print(f"rnfc-cosim sweep: interrupted; continue with: rnfc-cosim sweep {args.spec} --out {out} --resume",
              file=sys.stderr)
        return 130
    if not result.completed:
        return 1
    for role in ("summary", "distribution", "worst_case", "runs"):
        if role in result.files:
            print(result.files[role])
    return 0
