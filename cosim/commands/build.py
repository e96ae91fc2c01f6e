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
    from ..fmus.build import build_fmus

    try:
        paths = build_fmus(args.out, force=args.force)
    except (OSError, RuntimeError, ValueError) as exc:  # ValueError: pythonfmu's builder
        logger.error("building the FMUs into %s failed: %s", args.out, exc)
        return 1
    for path in paths.values():
        print(path)
    return 0
