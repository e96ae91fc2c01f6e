"""Argument types and options shared by the experiment commands (``paper``, ``step-study``)."""
from __future__ import annotations

import argparse
from pathlib import Path


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite positive number, got {text}")
    return value


def worker_count(text: str) -> int:
    """An argparse type: a whole number of worker processes >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def add_location_arguments(parser: argparse.ArgumentParser, defaults) -> None:
    """``--out``, ``--fmu-dir`` and ``--config``, with defaults from a settings object."""
    parser.add_argument("--out", type=Path, default=defaults.out_dir, metavar="DIR",
                        help=f"output folder (default: {defaults.out_dir})")
    parser.add_argument("--fmu-dir", type=Path, default=defaults.fmu_dir, metavar="DIR",
                        help=f"where the FMUs are (re)built when missing or stale (default: {defaults.fmu_dir})")
    parser.add_argument("--config", type=Path, default=None, metavar="TOML",
                        help="system description (default: the project's experiments/paper.toml)")


def location_words(command: str, settings) -> list[str]:
    """The start of the command line that reproduces `settings`: command, --out, --fmu-dir, --config."""
    words = ["rnfc-cosim", command, "--out", str(settings.out_dir), "--fmu-dir", str(settings.fmu_dir)]
    if settings.config is not None:
        words += ["--config", str(settings.config)]
    return words
