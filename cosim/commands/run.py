"""``rnfc-cosim run CONFIG``: co-simulate a system description, write result.csv and run.json."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

HELP = "co-simulate the FMUs of a TOML system description; write result.csv and run.json"

_log = logging.getLogger("cosim.run")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", metavar="CONFIG", help="TOML system description")
    parser.add_argument("--set", dest="assignments", action="append", default=[],
                        metavar="INSTANCE.VARIABLE=VALUE",
                        help="start value of a parameter or input (repeatable)")
    parser.add_argument("--step-size", type=float, metavar="H", help="base communication step h (s)")
    parser.add_argument("--stop-time", type=float, metavar="T", help="stop time (s)")
    parser.add_argument("--output-interval", type=float, metavar="DT",
                        help="recording interval (s), a multiple of h")
    parser.add_argument("--algorithm", choices=("jacobi", "gauss-seidel"), help="coupling algorithm")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output directory (default: results/run-<config name>)")


def parse_assignments(assignments: list[str]) -> dict[str, str]:
    """``["a.b=1", ...]`` -> ``{"a.b": "1"}``; UsageError for an item without '='."""
    from ..master.errors import UsageError

    values: dict[str, str] = {}
    for item in assignments:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"--set {item!r}: expected INSTANCE.VARIABLE=VALUE")
        values[name.strip()] = value
    return values


#: experiment fields that have a command-line option of the same name
_EXPERIMENT_OPTIONS = ("step_size", "stop_time", "output_interval", "algorithm")


def apply_overrides(system, args):
    """The system with the command line's --set and experiment options applied."""
    if args.assignments:
        system = system.with_parameters(parse_assignments(args.assignments), key="--set")
    from ..master.errors import ConfigError

    changes = {field: getattr(args, field) for field in _EXPERIMENT_OPTIONS
               if getattr(args, field) is not None}
    if not changes:
        return system
    try:
        return system.replace(**changes)
    except ConfigError as exc:
        field = exc.key.rpartition(".")[2] if exc.key else None
        if field not in changes:
            raise
        # the value came from the command line, not from the file: say so
        option = "--" + field.replace("_", "-")
        raise ConfigError(f"{exc.rule} (given on the command line; the configuration is {exc.source})",
                          key=option) from None


def main(args: argparse.Namespace) -> int:
    from ..master.api import RUN_SIGNALS
    from ..master.interrupts import DeferredInterrupts

    # from here to the last byte of run.json, Ctrl-C, SIGTERM and SIGHUP only ask the run to
    # stop: one during loading is taken before the first instance is made (status "interrupted")
    with DeferredInterrupts(RUN_SIGNALS):
        from .. import load_system, run_to_directory
        from ._options import prepare_output_dir, refused_leaves_no_folder

        system = apply_overrides(load_system(args.config), args)
        out = Path(args.out) if args.out else Path("results") / f"run-{Path(args.config).stem}"
        # exit 2 from here (an FMU refusing its parameters) removes the folders made here
        with refused_leaves_no_folder(out):
            prepare_output_dir(out)  # UsageError (exit 2) before anything runs
            result = run_to_directory(system, out, progress=None, command=["rnfc-cosim", *sys.argv[1:]])
        return _report(result, out)


def _report(result, out: Path) -> int:
    """Say how the run ended (one line; a note first for an early end) and return the exit status."""
    from ._options import failure_line

    if result.completed:
        if result.stopped_early is not None:  # not a failure, but not the planned end either: say so
            print(f"rnfc-cosim run: completed early: {result.stopped_early}", file=sys.stderr)
        print(f"rnfc-cosim run: wrote {out / 'result.csv'} and {out / 'run.json'} "
              f"({result.steps} steps, {result.sample_count} samples, {result.wall_time:.2f} s)")
        return 0
    if result.sample_count:
        extent = f"{result.sample_count} samples, up to t = {result.last_time:.9g} s"
    else:
        extent = "no samples: the run stopped before the first one"
    what = "interrupted" if result.interrupted else "simulation failed"
    print(f"rnfc-cosim run: {what}: {failure_line(result.error)}; partial results ({extent}) in {out}",
          file=sys.stderr)
    return 1
