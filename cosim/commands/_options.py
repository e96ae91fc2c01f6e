"""Argument types and options shared by the experiment commands (``paper``, ``step-study``)."""
from __future__ import annotations

import argparse
import contextlib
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


def prepare_output_dir(path, option: str = "--out") -> Path:
    """Create the output folder `path` and make sure a file can be written into it.

    Called before anything is built or run, so that a bad output path costs nothing.

    Raises
    ------
    UsageError
        One line naming the option, the path and the reason (a file, a read-only
        folder, no permission...): exit status 2.
    """
    import os
    import tempfile

    from ..master.errors import UsageError

    path = Path(path)
    try:
        # inside the try: stat itself fails for a name too long (ENAMETOOLONG) or a NUL byte
        if path.exists() and not path.is_dir():
            raise UsageError(f"{option} {path}: is a file, not a folder")
        path.mkdir(parents=True, exist_ok=True)
        descriptor, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(descriptor)
        os.unlink(probe)
    except UsageError:
        raise
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise UsageError(f"{option} {path}: cannot write there ({reason})") from None
    return path


@contextlib.contextmanager
def refused_leaves_no_folder(path):
    """Within: the output folder `path` (and parents) that this command makes are removed
    again, if empty, when the command is refused (ConfigError or UsageError: exit 2), as a
    refused ``cp`` or ``tar -x`` leaves no half-made target.  The folders are noted on entry."""
    from ..master.errors import ConfigError, UsageError
    from ..master.output_folder import missing_folders, remove_empty_folders

    created = missing_folders(Path(path))
    try:
        yield
    except (ConfigError, UsageError):
        remove_empty_folders(created)
        raise


def prepare_output_file(path, option: str) -> Path:
    """Check that the file `path` can be written (its folder is created); nothing else is touched.

    Raises
    ------
    UsageError
        When `path` is a folder or its folder cannot be written (exit status 2).
    """
    from ..master.errors import UsageError

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a folder, not a file")
    if path.parent.exists() and not path.parent.is_dir():
        raise UsageError(f"{option} {path}: {path.parent} is a file, not a folder")
    prepare_output_dir(path.parent, option=f"{option} {path}: folder")
    return path


def failure_line(error) -> str:
    """One line for a failed run (see :func:`cosim.master.errors.failure_summary`)."""
    from ..master.errors import failure_summary

    return failure_summary("" if error is None else str(error))
