"""``rnfc-cosim step-study``: sweep the communication step for each rho and find the largest stable one.

Writes step_study.png, step_study.md, step_study.csv (every run), limits.csv and
manifest.json.  Exit status: 0 when the study ran (unstable steps are findings, not
failures, logged at INFO), 1 when it could not run or after Ctrl-C (manifest.json says
"interrupted"; step_study.csv holds the runs that came back), 2 for bad options,
configuration or path.
"""
from __future__ import annotations

import argparse
import logging

from ..master.errors import SimulationError
from ._options import add_location_arguments, location_words, positive_float, worker_count

HELP = "sweep the communication step per rho: largest stable step and error growth (plot and tables)"

_log = logging.getLogger(__name__)


def _milliseconds(text: str) -> float:
    return positive_float(text) * 1e-3


def configure(parser: argparse.ArgumentParser) -> None:
    from ..experiments.step_study import StepStudySettings

    defaults = StepStudySettings()
    add_location_arguments(parser, defaults)
    parser.add_argument("--rho", type=positive_float, nargs="+", default=list(defaults.rhos), metavar="RHO",
                        help="attenuation levels (default: 0.04 0.08 0.12)")
    parser.add_argument("--coupling", nargs="+", choices=("gauss-seidel", "jacobi"),
                        default=list(defaults.couplings), metavar="COUPLING",
                        help="couplings to study: gauss-seidel (the configured order) and/or jacobi "
                             "(default: " + " ".join(defaults.couplings) + ")")
    parser.add_argument("--steps", type=_milliseconds, nargs="+", default=list(defaults.steps), metavar="MS",
                        help="grid of communication steps in ms, run through the master "
                             "(default: " + " ".join(f"{s * 1e3:g}" for s in defaults.steps) + ")")
    parser.add_argument("--stop-time", type=positive_float, default=defaults.stop_time, metavar="S",
                        help=f"end time of every run in s (default: {defaults.stop_time:g})")
    parser.add_argument("--settle-time", type=float, default=defaults.settle_time, metavar="S",
                        help=f"max |e| is taken from this time on, in s (default: {defaults.settle_time:g})")
    parser.add_argument("--error-limit", type=positive_float, default=defaults.error_limit, metavar="RAD",
                        help=f"a completed run with max |e| after the settle time above this is unstable "
                             f"(default: {defaults.error_limit:g})")
    parser.add_argument("--no-bisect", action="store_true",
                        help="grid only: no bisection (monolithic loop) and no confirmation runs")
    parser.add_argument("--rel-tol", type=positive_float, default=defaults.rel_tol, metavar="FRACTION",
                        help=f"bisect until the bracket is this narrow, relative (default: {defaults.rel_tol:g})")
    parser.add_argument("--jobs", type=worker_count, default=defaults.jobs, metavar="N",
                        help=f"worker processes for the master runs (default: {defaults.jobs})")


def _command(settings) -> list[str]:
    words = location_words("step-study", settings)
    words += ["--rho", *(f"{rho:g}" for rho in settings.rhos), "--coupling", *settings.couplings,
              "--steps", *(f"{step * 1e3:g}" for step in settings.steps),
              "--stop-time", f"{settings.stop_time:g}", "--settle-time", f"{settings.settle_time:g}",
              "--error-limit", f"{settings.error_limit:g}", "--rel-tol", f"{settings.rel_tol:g}"]
    if not settings.bisect:
        words.append("--no-bisect")
    return words + ["--jobs", str(settings.jobs)]


def main(args: argparse.Namespace) -> int:
    import sys

    from ..experiments.runner import check_paper_config
    from ..experiments.step_study import StepStudySettings, check_step_study_settings, run_step_study
    from ._options import prepare_output_dir, refused_leaves_no_folder

    settings = StepStudySettings(
        out_dir=args.out, fmu_dir=args.fmu_dir, config=args.config, rhos=tuple(args.rho), couplings=tuple(args.coupling),
        steps=tuple(args.steps),
        stop_time=args.stop_time, settle_time=args.settle_time, error_limit=args.error_limit,
        bisect=not args.no_bisect, rel_tol=args.rel_tol, jobs=args.jobs)
    check_step_study_settings(settings)  # UsageError -> exit 2 (cosim.cli)
    check_paper_config(settings.config)  # ConfigError -> exit 2
    prepare_output_dir(settings.fmu_dir, "--fmu-dir")
    try:
        # an FMU refusing a case's parameters (exit 2) removes the --out folders made here
        with refused_leaves_no_folder(settings.out_dir):
            prepare_output_dir(settings.out_dir, "--out")
            result = run_step_study(settings, progress=None, command=_command(settings))
    except (RuntimeError, SimulationError) as exc:
        _log.debug("the step study failed", exc_info=True)
        print(f"rnfc-cosim step-study: failed: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    if result.interrupted:
        print(f"rnfc-cosim step-study: interrupted; {len(result.points)} finished run(s) in "
              f"{settings.out_dir / 'step_study.csv'}, manifest.json says \"interrupted\"", file=sys.stderr)
        return 1
    unstable = sum(1 for p in result.points if not p.stable)
    print(f"rnfc-cosim step-study: wrote step_study.png, step_study.md, step_study.csv, limits.csv and "
          f"manifest.json to {settings.out_dir} ({len(result.points)} runs, {unstable} of them "
          f"unstable: findings, not failures)")
    return 0
