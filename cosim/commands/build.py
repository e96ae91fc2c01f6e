"""``rnfc-cosim build``: write PendulumPlant.fmu and RNFCController.fmu.

Each FMU is rebuilt only when the hash of its sources changed (``--force`` rebuilds
anyway). The hash, the project version and the GUID are stored in the FMU's
``resources/build-info.json`` and its modelDescription.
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


def main(args: argparse.Namespace) -> int:
    import sys

    from ..fmus.build import FMU_SPECS, build_fmus, read_build_info, source_hash
    from ._options import prepare_output_dir

    out = prepare_output_dir(args.out)  # UsageError (exit 2) before anything is built
    current = set()
    for spec in FMU_SPECS:
        target = out / f"{spec.model}.fmu"
        info = read_build_info(target) if target.exists() else None
        if not args.force and info is not None and info.get("source_hash") == source_hash(spec)[0]:
            current.add(spec.model)
    try:
        paths = build_fmus(out, force=args.force)
    except (RuntimeError, ValueError) as exc:  # ValueError: pythonfmu's builder
        logger.debug("build failed", exc_info=True)
        print(f"rnfc-cosim build: building the FMUs into {out} failed: {exc}", file=sys.stderr)
        return 1
    parts = [f"{path} {'up to date, skipped' if model in current else 'built'}"
             for model, path in paths.items()]
    print(f"rnfc-cosim build: {'; '.join(parts)}")
    return 0
