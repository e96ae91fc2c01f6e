"""Simulation results and the files that hold them: ``result.csv`` and ``run.json``.

``run.json`` is written atomically: to a temporary file in the same directory,
flushed and synced, then renamed over the target.  ``result.csv`` is streamed
while the run goes on (:class:`ResultStream`): it is written as
``result.csv.partial``, flushed at least once a second, and renamed to
``result.csv`` when the run ends, so a file called ``result.csv`` is always
whole, and a killed run leaves its samples up to the last flush readable.
The output folder's checks and lock are in :mod:`.output_folder`.
"""
from __future__ import annotations

import datetime
import errno
import hashlib
import itertools
import json
import os
import platform
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .errors import SimulationError, SimulationTerminated
from .observers import Observer

__all__ = ["SimulationResult", "write_csv", "read_csv", "write_manifest", "manifest",
           "atomic_write_bytes", "fsync_folder", "format_rows", "ResultStream", "MANIFEST_FORMAT"]

#: version of the run.json layout (2: streamed result with its sha256, pid, stopped_early)
MANIFEST_FORMAT = 2


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`cosim.simulate` and :func:`cosim.run_to_directory` return.

    Attributes
    ----------
    completed : bool
        Whether the run reached its end: its stop time, or an instance that ended it early
        as FMI allows (then `stopped_early` says where and why).
    error : SimulationError or None
        Why it did not complete (an FMU failure, a write failure or an interruption).
    steps : int
        Base steps taken.
    wall_time : float
        Seconds from the start of instantiation to the end of the run (closing included).
    system : SystemDescription
        What was run.
    interrupted : bool
        True when the run was stopped by a signal (Ctrl-C; for run_to_directory also
        SIGTERM and SIGHUP).
    started_at : str
        UTC start time, ISO 8601.
    sample_count : int
        Samples recorded.
    last_time : float or None
        Time (s) of the last sample.
    columns : tuple of str
        The recorded ``instance.variable`` names, in column order.
    stopped_early : SimulationTerminated or None
        The instance, time and reason when an instance ended the run before its stop time.
    result_path : Path or None
        The CSV file that holds the samples (run_to_directory), else None.
    recorded : numpy structured array or None
        The samples held in memory (simulate), or None when they were streamed to
        `result_path`; read them through :attr:`data`.
    """

    completed: bool
    error: SimulationError | None
    steps: int
    wall_time: float
    system: Any
    interrupted: bool = False
    started_at: str = ""
    sample_count: int = 0
    last_time: float | None = None
    columns: tuple[str, ...] = ()
    stopped_early: SimulationTerminated | None = None
    result_path: Path | None = None
    recorded: np.ndarray | None = field(default=None, repr=False)

    @property
    def partial(self) -> bool:
        return not self.completed

    @property
    def data(self) -> np.ndarray:
        """The samples, shape (sample_count,): fields ``time`` (s) and the columns.

        For a streamed result this reads `result_path` on first use (and keeps it).
        """
        if self.recorded is not None:
            return self.recorded
        cached = self.__dict__.get("_loaded")
        if cached is None:
            if self.result_path is not None:
                cached = read_csv(self.result_path)
            else:
                cached = np.empty(0, dtype=[(name, np.float64) for name in ("time", *self.columns)])
            self.__dict__["_loaded"] = cached  # frozen: cache beside the fields
        return cached

    def __getitem__(self, name: str) -> np.ndarray:
        """The column `name` (``time`` or ``instance.variable``)."""
        return self.data[name]


def fsync_folder(folder: Path) -> None:
    """Sync `folder` itself, so that a rename into it survives a crash of the machine."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP):  # a file system that cannot sync folders
            raise
    finally:
        os.close(fd)


def _create_unique(folder: Path, prefix: str) -> tuple[int, str]:
    """Create a new file ``folder/prefix<random>.tmp`` with the mode a plain open() gives (0666
    less the umask, applied by the kernel: the umask is never set, which would race with
    other threads); return its descriptor and path."""
    for _ in range(100):
        name = os.path.join(folder, f"{prefix}{os.urandom(6).hex()}.tmp")
        try:
            return os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a temporary file {prefix}*.tmp in {folder}")


def atomic_write_bytes(path: Path, payload: bytes) -> None:
    """Write `payload` to `path` through a temporary file and a rename.

    The file is written, synced, renamed over `path`, and the folder synced, so that after a
    crash `path` holds either the old content or the whole new one.  It gets the mode a plain
    ``open(path, "wb")`` would give it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp_name = _create_unique(path.parent, f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(payload)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    fsync_folder(path.parent)


def format_rows(matrix: np.ndarray) -> bytes:
    """CSV rows of a 2-D float array: ``%.17g`` (exact round trip), comma-separated.

    The same text as ``np.savetxt(..., fmt="%.17g", delimiter=",")``, without its per-row
    Python call.
    """
    if not len(matrix):
        return b""
    row_format = ",".join(["%.17g"] * matrix.shape[1]) + "\n"
    return "".join([row_format % tuple(row) for row in matrix.tolist()]).encode("ascii")


def _header(names: Sequence[str]) -> bytes:
    """The header line; a name with a comma or a quote (an FMI 3.0 array element such as
    ``m.y[1,2]``) is quoted as RFC 4180 writes it, ``"m.y[1,2]"``."""
    quoted = ('"' + name.replace('"', '""') + '"' if any(c in name for c in ',"\r\n') else name
              for name in names)
    return (",".join(quoted) + "\n").encode("utf-8")


def _header_names(line: str) -> list[str]:
    """The column names of a header line written by :func:`_header`."""
    import csv

    return next(csv.reader([line.rstrip("\r\n")]))


def write_csv(path: Path, data: np.ndarray) -> None:
    """Write a structured array as CSV, atomically: a header of field names, then rows (``%.17g``)."""
    names = data.dtype.names
    matrix = np.column_stack([data[name] for name in names]) if len(data) else np.empty((0, len(names)))
    atomic_write_bytes(path, _header(names) + format_rows(matrix))


def read_csv(path: Path) -> np.ndarray:
    """Read a result.csv (or a result.csv.partial) back into a structured array.

    A partial file whose writer was killed can end in a row cut short: a last line
    without its newline is left out.
    """
    with open(path, encoding="utf-8", newline="") as stream:
        names = _header_names(stream.readline())
        # only a killed writer's last line can lack its newline; a generator keeps the file streamed
        first = stream.readline()
        if not first.endswith("\n"):  # no complete row
            matrix = np.empty((0, len(names)))
        else:
            complete = itertools.chain((first,), (line for line in stream if line.endswith("\n")))
            matrix = np.loadtxt(complete, delimiter=",", ndmin=2)
    out = np.empty(matrix.shape[0], dtype=[(name, np.float64) for name in names])
    for i, name in enumerate(names):
        out[name] = matrix[:, i] if matrix.size else []
    return out


class ResultStream(Observer):
    """Streams the samples to ``<name>.partial`` while the run goes on; renames it at the end.

    Samples are kept in a buffer of at most :attr:`chunk_rows` rows; the buffer is written
    when it is full and, by a background thread, at least every `flush_interval` seconds of
    wall time, so memory stays bounded whatever the run length and a killed process (SIGKILL,
    a crashing FMU) leaves its samples up to the last flush in the partial file.  Each write
    is one ``os.write`` of whole rows.  :meth:`close` writes the rest, syncs the file and
    renames it to its final name.  The sha256 of everything written is kept as it goes.

    Parameters
    ----------
    path : Path
        The final file, e.g. ``out/result.csv``; it is written as ``out/result.csv.partial``.
    columns : sequence of str
        The recorded ``instance.variable`` names (after ``time``).
    flush_interval : float
        Seconds of wall time between two flushes at most.
    chunk_rows : int
        Rows buffered at most.
    """

    def __init__(self, path: Path, *, columns: Sequence[str], flush_interval: float = 1.0,
                 chunk_rows: int = 4096):
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.columns = tuple(columns)
        self.flush_interval = flush_interval
        self.chunk_rows = chunk_rows
        self.sample_count = 0
        self.last_time: float | None = None
        self.bytes_written = 0
        self.flushes = 0
        self._sha256 = hashlib.sha256()
        self._buffer = np.empty((chunk_rows, len(self.columns) + 1))
        self._buffered = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fd: int | None = None
        self._write_error: OSError | None = None
        self.final_path: Path | None = None

    # -- file --------------------------------------------------------------------------
    def open(self) -> None:
        """Create the partial file (replacing an old one) with its header; start the flusher."""
        self.partial_path.unlink(missing_ok=True)
        self._fd = os.open(self.partial_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o666)
        self._write(_header(("time", *self.columns)))
        self._thread = threading.Thread(target=self._flush_periodically, name="cosim-result-flush",
                                        daemon=True)
        self._thread.start()

    def _write(self, payload: bytes) -> None:
        view = memoryview(payload)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
        self._sha256.update(payload)
        self.bytes_written += len(payload)

    def _flush_locked(self) -> None:
        if not self._buffered or self._write_error is not None:
            return
        rows = self._buffer[:self._buffered]
        self._buffered = 0
        try:
            self._write(format_rows(rows))
        except OSError as exc:
            self._write_error = exc
        self.flushes += 1

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self.flush_interval):
            with self._lock:
                self._flush_locked()

    def flush(self) -> None:
        """Write the buffered rows now."""
        with self._lock:
            self._flush_locked()

    @property
    def sha256(self) -> str:
        """Hex sha256 of the bytes written so far (of the whole file once closed)."""
        return self._sha256.hexdigest()

    # -- observer ----------------------------------------------------------------------
    def started(self, *, columns, sample_count, system) -> None:
        if tuple(columns) != self.columns:
            raise ValueError(f"ResultStream: columns {tuple(columns)} differ from {self.columns}")

    def sampled(self, step, time, values) -> None:
        if self._write_error is not None:
            raise SimulationError(f"cannot write {self.partial_path.name}: {self._write_error}; "
                                  "the samples up to the last flush are in it", time=time)
        with self._lock:
            row = self._buffer[self._buffered]
            row[0] = time
            row[1:] = values
            self._buffered += 1
            if self._buffered == self.chunk_rows:
                self._flush_locked()
        self.sample_count += 1
        self.last_time = time

    def finished(self, *, steps, completed, error) -> None:
        self.flush()

    def close(self) -> Path:
        """Write the rest, sync, close and rename to the final name; return the file's path.

        After a write failure the file keeps its ``.partial`` name (it may lack rows),
        and OSError is raised.
        """
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._fd is None:
            return self.final_path
        self.flush()
        fd, self._fd = self._fd, None
        try:
            if self._write_error is None:
                os.fsync(fd)
        except OSError as exc:
            self._write_error = exc
        finally:
            os.close(fd)
        self.final_path = self.partial_path
        if self._write_error is not None:
            raise self._write_error
        os.replace(self.partial_path, self.path)  # on failure the file keeps its partial name
        self.final_path = self.path
        fsync_folder(self.path.parent)
        return self.path

    def discard(self) -> None:
        """Stop the flusher, close and delete the partial file (the run never started)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self.partial_path.unlink(missing_ok=True)


def _version(distribution: str, module: str) -> str | None:
    """The version of `module` as this process runs it (its ``__version__``, when imported), else
    the installed `distribution`'s (``importlib.metadata``, imported only then: its import alone
    costs a run about 30 ms). For pythonfmu that is the copy an FMU bundles, when one runs here."""
    version = getattr(sys.modules.get(module), "__version__", None)
    if isinstance(version, str):
        return version
    from importlib import metadata

    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _status(result: SimulationResult) -> str:
    if result.completed:
        return "completed"
    return "interrupted" if result.interrupted else "failed"


def manifest(result: SimulationResult, *, command: Sequence[str] | None = None,
             files: dict[str, Any] | None = None) -> dict[str, Any]:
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
    early = result.stopped_early
    if result.recorded is not None:
        samples = int(len(result.recorded))
        last_time = float(result.recorded["time"][-1]) if samples else None
        columns = list(result.recorded.dtype.names)
    else:
        samples, last_time, columns = result.sample_count, result.last_time, ["time", *result.columns]
    return {
        "format": MANIFEST_FORMAT,
        "status": _status(result),
        "completed": result.completed,
        "partial": not result.completed,
        "interrupted": result.interrupted,
        "stopped_early": None if early is None else {
            "instance": early.instance, "time": early.time, "reason": early.reason},
        "error": None if error is None else {
            "type": type(error).__name__, "message": str(error),
            "instance": getattr(error, "instance", None), "time": getattr(error, "time", None),
            "function": getattr(error, "function", None), "status": getattr(error, "status", None),
            "log": list(getattr(error, "log", ())),
        },
        "steps": result.steps,
        "planned_steps": system.base_step_count,
        "samples": samples,
        "last_time": last_time,
        "wall_time_s": result.wall_time,
        "started_at": result.started_at,
        "written_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "pid": os.getpid(),
        "command": list(command) if command is not None else None,
        "config_source": system.source,
        "configuration": system.to_dict(),
        "fmus": fmus,
        "columns": columns,
        "files": files or {},
        "tools": {
            "rnfc-cosim": _version("rnfc-cosim", "cosim"), "fmpy": _version("fmpy", "fmpy"),
            "pythonfmu": _version("pythonfmu", "pythonfmu"), "numpy": _version("numpy", "numpy"),
            "python": platform.python_version(),
        },
        "platform": {"system": platform.platform(), "machine": platform.machine(),
                     "python_implementation": platform.python_implementation(),
                     "byteorder": sys.byteorder},
    }


def write_manifest(path: Path, content: dict[str, Any]) -> None:
    """Write run.json atomically."""
    atomic_write_bytes(path, (json.dumps(content, indent=2, default=str) + "\n").encode("utf-8"))
