"""The studies' manifests: never left saying "running" by a study that an error stopped."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

from ..master.results import write_manifest


def failure_entry(error: BaseException | None) -> dict:
    """The manifest's ``"error"`` entry for a study that `error` stopped (empty for None)."""
    return {} if error is None else {"error": f"{type(error).__name__}: {error}"}


def mark_failed(path: Path, header: dict, started: float, error: BaseException) -> None:
    """Rewrite the manifest at ``path`` as failed: a study stopped by an unexpected error.

    The paper and step studies write ``"status": "running"`` before their first case; an error
    that is neither a refused configuration nor Ctrl-C (the callers handle both) would
    otherwise leave that claim behind a dead process.  The files written so far stay, and the
    manifest says they are partial and why the study stopped.  A failure to write it is
    ignored, so that the caller re-raises the original error.
    """
    with contextlib.suppress(OSError):
        write_manifest(path, {**header, "status": "failed", "completed": False, "partial": True,
                              "interrupted": False, "wall_time_s": time.perf_counter() - started,
                              **failure_entry(error)})
