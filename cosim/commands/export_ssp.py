"""``rnfc-cosim export-ssp CONFIG OUT.ssp``: write the system as an SSP 1.0 package."""
from __future__ import annotations

import argparse
import logging

HELP = "export a TOML system description as an SSP 1.0 package (SystemStructure.ssd + FMUs)"

_log = logging.getLogger("cosim.export_ssp")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", metavar="CONFIG", help="TOML system description")
    parser.add_argument("out", metavar="OUT.ssp", help="the SSP package to write")
    parser.add_argument("--set", dest="assignments", action="append", default=[],
                        metavar="INSTANCE.VARIABLE=VALUE",
                        help="start value of a parameter or input (repeatable)")


def main(args: argparse.Namespace) -> int:
    import sys

    from .. import load_system
    from ..master.ssp import export_ssp
    from ._options import prepare_output_file
    from .run import parse_assignments

    system = load_system(args.config)
    if args.assignments:
        system = system.with_parameters(parse_assignments(args.assignments), key="--set")
    prepare_output_file(args.out, "OUT.ssp")  # UsageError (exit 2) before anything is written
    path = export_ssp(system, args.out)
    print(f"rnfc-cosim export-ssp: wrote {path} ({len(system.instances)} components, "
          f"{len(system.connections)} connections)")
    return 0
