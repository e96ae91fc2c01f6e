"""The ``rnfc-cosim`` command line: one sub-command per module in :mod:`cosim.commands`.

Each command module defines ``HELP`` (one line), ``configure(parser)`` to add
its arguments, and ``main(args) -> int`` to run.  The exit status follows
the Unix convention used throughout the project:

* 0 -- success;
* 1 -- the simulation (or the validation) failed;
* 2 -- bad usage or a bad configuration; nothing was run.

Diagnostics go to standard error, results to files or standard output.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .master.errors import ConfigError, UsageError

#: sub-command name -> module under cosim.commands
COMMANDS = {
    "build": "build",
    "run": "run",
    "export-ssp": "export_ssp",
    "validate": "validate",
    "reference": "reference",
    "paper": "paper",
    "step-study": "step_study",
}

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rnfc-cosim",
        description="Co-simulate the RNFC controller and the 2-D inverted pendulum as FMI 2.0 FMUs.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-v: info, -vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"cosim.commands.{module_name}")
        command_parser = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.configure(command_parser)
        command_parser.set_defaults(_main=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    level = {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="rnfc-cosim: %(levelname)s: %(name)s: %(message)s")
    try:
        return int(args._main(args))
    except (ConfigError, UsageError) as exc:
        print(f"rnfc-cosim {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        # a reader such as `head` went away: not our failure, but stop quietly
        sys.stderr.close()
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
