"""``rnfc-cosim build``: write PendulumPlant.fmu and RNFCController.fmu.

Each FMU is rebuilt only when the hash of its sources changed (``--force`` rebuilds
anyway). The hash, the project version and the GUID are stored in the FMU's
``resources/build-info.json`` and its modelDescription.

The FMUs' linux64 binary is compiled from ``fmu_launcher/`` with the system C compiler
(``cc``; Debian: ``apt-get install gcc``). In hosts that are not Python it runs the model in a
worker process with the interpreter ``--python`` names (default: the one running this command).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

HELP = "build the PendulumPlant and RNFCController FMUs (skipped when the sources are unchanged)"

logger = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("build/fmus"), metavar="DIR",
                        help="output folder, relative to the current directory (default: build/fmus)")
    parser.add_argument("--force", action="store_true",
                        help="rebuild even when the source hash of an FMU is unchanged")
    parser.add_argument("--python", metavar="PATH", default=None,
                        help="Python interpreter (with numpy and scipy) that runs the model in "
                             "hosts that are not Python (default: the one running this command; "
                             "RNFC_FMU_PYTHON overrides it at run time)")


def main(args: argparse.Namespace) -> int:
    import os
    import sys

    from ..fmus.build import FMU_SPECS, build_fmus, read_build_info, source_hash
    from ._options import prepare_output_dir

    out = prepare_output_dir(args.out)  # UsageError (exit 2) before anything is built
    python = os.path.abspath(args.python if args.python is not None else sys.executable)
    current = set()
    for spec in FMU_SPECS:
        target = out / f"{spec.model}.fmu"
        info = read_build_info(target) if target.exists() else None
        if (not args.force and info is not None and info.get("source_hash") == source_hash(spec)[0]
                and info.get("worker_python") == python):
            current.add(spec.model)
    try:
        paths = build_fmus(out, force=args.force, python=args.python)
    except (OSError, RuntimeError, ValueError) as exc:  # ValueError: pythonfmu's builder
        logger.debug("build failed", exc_info=True)
        print(f"rnfc-cosim build: building the FMUs into {out} failed: {exc}", file=sys.stderr)
        return 1
    parts = [f"{path} {'up to date, skipped' if model in current else 'built'}"
             for model, path in paths.items()]
    print(f"rnfc-cosim build: {'; '.join(parts)}")
    return 0
