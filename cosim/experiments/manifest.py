"""The experiments' manifest.json: written atomically, and never left "running" by a study that died."""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

from ..master.results import atomic_write_bytes


def write_json(path: Path, content: dict) -> None:
    """Write ``content`` as indented JSON, atomically (a reader sees the old file or the new one)."""
    atomic_write_bytes(path, (json.dumps(content, indent=2, default=str) + "\n").encode("utf-8"))


def mark_failed(path: Path, header: dict, started: float, error: BaseException) -> None:
    """Rewrite the manifest at ``path`` as failed: a study stopped by an unexpected error.

    The paper and step studies write ``"status": "running"`` before their first case; an error
    that is neither a refused configuration nor Ctrl-C (the callers handle both) would
    otherwise leave that claim behind a dead process.  The files written so far stay, and the
    manifest says they are partial and why the study stopped.  A failure to write it is
    ignored, so that the caller re-raises the original error.
    """
    with contextlib.suppress(OSError):
        write_json(path, {**header, "status": "failed", "completed": False, "partial": True,
                          "interrupted": False, "wall_time_s": time.perf_counter() - started,
                          "error": f"{type(error).__name__}: {error}"})
