"""Simulation results and the files that hold them: ``result.csv`` and ``run.json``.

Both files are written atomically: to a temporary file in the same directory,
flushed and synced, then renamed over the target, so that a crash never leaves
a truncated file that looks complete.
"""
from __future__ import annotations

import datetime
import io
import json
import os
import platform
import sys
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .errors import SimulationError

__all__ = ["SimulationResult", "write_csv", "read_csv", "write_manifest", "manifest",
           "atomic_write_bytes", "MANIFEST_FORMAT"]

#: version of the run.json layout
MANIFEST_FORMAT = 1


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`cosim.simulate` returns.

    Attributes
    ----------
    data : numpy structured array, shape (samples,)
        Field ``time`` (s) and one float64 field per recorded ``instance.variable``;
        the samples up to the last output point reached (all of them when completed).
    completed : bool
        Whether the run reached its stop time.
    error : SimulationError or None
        Why it did not (an FMU failure or an interruption).
    steps : int
        Base steps taken.
    wall_time : float
        Seconds from the start of instantiation to the end of the run (closing included).
    system : SystemDescription
        What was run.
    interrupted : bool
        True when the run was stopped by KeyboardInterrupt (Ctrl-C).
    started_at : str
        UTC start time, ISO 8601.
    """

    data: np.ndarray
    completed: bool
    error: SimulationError | None
    steps: int
    wall_time: float
    system: Any
    interrupted: bool = False
    started_at: str = ""

    @property
    def partial(self) -> bool:
        return not self.completed

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(self.data.dtype.names[1:])

    def __getitem__(self, name: str) -> np.ndarray:
        """The column `name` (``time`` or ``instance.variable``)."""
        return self.data[name]


def _umask() -> int:
    mask = os.umask(0)  # the only portable way to read the umask is to set it
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write `payload` to `path` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(payload)
            stream.flush()
            # mkstemp creates the file 0600; give the result the mode a plain open() would
            os.fchmod(stream.fileno(), 0o666 & ~_umask())
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise


def write_csv(path: Path, data: np.ndarray) -> None:
    """Write a structured array as CSV: a header of field names, then rows (``%.17g``)."""
    text = io.StringIO()
    names = data.dtype.names
    text.write(",".join(names) + "\n")
    if len(data):
        matrix = np.column_stack([data[name] for name in names])
        np.savetxt(text, matrix, delimiter=",", fmt="%.17g")
    atomic_write_bytes(path, text.getvalue().encode("utf-8"))


def read_csv(path: Path) -> np.ndarray:
    """Read a result.csv back into a structured array (fields as in the header)."""
    with open(path, encoding="utf-8") as stream:
        names = stream.readline().strip().split(",")
        matrix = np.loadtxt(stream, delimiter=",", ndmin=2)
    out = np.empty(matrix.shape[0], dtype=[(name, np.float64) for name in names])
    for i, name in enumerate(names):
        out[name] = matrix[:, i] if matrix.size else []
    return out


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def manifest(result: SimulationResult, *, command: Sequence[str] | None = None,
             files: dict[str, str] | None = None) -> dict[str, Any]:
    """The run.json content for `result` (JSON-safe)."""
    system = result.system
    fmus = []
    for spec in system.instances:
        fmus.append({
            "instance": spec.name,
            "path": None if spec.fmu is None else str(spec.fmu),
            "python": spec.python if spec.fmu is None else None,
            "model_name": spec.model.model_name,
            "guid": spec.model.guid,
            "sha256": spec.model.sha256,
            "generation_tool": spec.model.generation_tool,
        })
    error = result.error
    return {
        "format": MANIFEST_FORMAT,
        "status": ("completed" if result.completed
                   else "interrupted" if result.interrupted else "failed"),
        "completed": result.completed,
        "partial": not result.completed,
        "interrupted": result.interrupted,
        "error": None if error is None else {
            "type": type(error).__name__, "message": str(error),
            "instance": getattr(error, "instance", None), "time": getattr(error, "time", None),
            "function": getattr(error, "function", None), "status": getattr(error, "status", None),
            "log": list(getattr(error, "log", ())),
        },
        "steps": result.steps,
        "planned_steps": system.base_step_count,
        "samples": int(len(result.data)),
        "last_time": float(result.data["time"][-1]) if len(result.data) else None,
        "wall_time_s": result.wall_time,
        "started_at": result.started_at,
        "written_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": list(command) if command is not None else None,
        "config_source": system.source,
        "configuration": system.to_dict(),
        "fmus": fmus,
        "columns": list(result.data.dtype.names),
        "files": files or {},
        "tools": {
            "rnfc-cosim": _version("rnfc-cosim"), "fmpy": _version("fmpy"),
            "pythonfmu": _version("pythonfmu"), "numpy": _version("numpy"),
            "python": platform.python_version(),
        },
        "platform": {"system": platform.platform(), "machine": platform.machine(),
                     "python_implementation": platform.python_implementation(),
                     "byteorder": sys.byteorder},
    }


def write_manifest(path: Path, content: dict[str, Any]) -> None:
    """Write run.json atomically."""
    atomic_write_bytes(path, (json.dumps(content, indent=2, default=str) + "\n").encode("utf-8"))
