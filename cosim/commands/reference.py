"""``rnfc-cosim reference``: regenerate the reference traces from fmu_src.

Writes every case of :data:`cosim.traces.generators.CASES` (or those named by
``--cases``) in the FMI cross-check layout into ``--out`` (default
``results/reference``, so that the checked-in traces are never overwritten by
accident) and prints one line per case with its file sizes.  Regenerating the
checked-in traces is the explicit ``rnfc-cosim reference --out tests/reference``
(docs/traces-and-validation.md).

Exit status: 0 written; 1 a generator failed or Ctrl-C (the cases finished before it
stay written); 2 bad usage (unknown case, unusable --out).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "regenerate the reference traces (FMI cross-check layout) from the fmu_src models"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of ``reference`` to ``parser``."""
    parser.add_argument("--out", type=Path, default=Path("results/reference"), metavar="DIR",
                        help="output directory (default: results/reference; the checked-in traces "
                             "are regenerated with --out tests/reference)")
    parser.add_argument("--cases", nargs="+", metavar="CASE",
                        help="cases to write (default: all; see --list)")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")


def main(args: argparse.Namespace) -> int:
    """Run ``reference``; return the exit status."""
    from ..traces.generators import CASES, format_command, generate_references

    if args.list:
        width = max(len(case.name) for case in CASES)
        for case in CASES:
            print(f"{case.name:<{width}}  {case.description}")
        return 0
    from ._options import prepare_output_dir

    prepare_output_dir(args.out)  # UsageError (exit 2) before anything is generated
    argv = ["rnfc-cosim", "reference", "--out", str(args.out)]
    if args.cases:
        argv += ["--cases", *args.cases]
    try:
        written = generate_references(args.out, names=args.cases, command=format_command(argv))
    except (RuntimeError, FloatingPointError) as exc:
        print(f"rnfc-cosim reference: failed: {exc}", file=sys.stderr)
        return 1
    for case in written:
        files = ", ".join(f"{name} ({size:,} B)" for name, size in sorted(case.sizes.items()))
        print(f"{case.name}: {files}")
    print(f"rnfc-cosim reference: wrote {len(written)} case(s) to {args.out}")
    return 0
