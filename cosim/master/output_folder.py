"""The output folder of a run: checked before anything is loaded, locked while the run writes.

See docs/running.md for the rules and the messages.
"""
from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import shutil
from pathlib import Path
from typing import Sequence

from .errors import ConfigError

__all__ = ["OutputLock", "check_output_folder", "estimated_result_bytes", "missing_folders",
           "remove_empty_folders", "LOCK_NAME", "MAX_VALUE_BYTES"]

#: the advisory lock file in an output folder
LOCK_NAME = ".cosim.lock"
#: the widest a value can print with ``%.17g`` (``-2.2250738585072014e-308``) plus its comma
MAX_VALUE_BYTES = 25
#: room kept for run.json and the lock file on top of the estimated result
MANIFEST_RESERVE_BYTES = 1 << 20


def estimated_result_bytes(*, rows: int, columns: int) -> int:
    """An upper bound (bytes) of a result.csv of `rows` samples of `columns` values besides time."""
    return rows * (columns + 1) * MAX_VALUE_BYTES


def missing_folders(out: Path) -> list[Path]:
    """`out` and those of its parents that do not exist yet, deepest first (empty if `out` exists).

    Taken before a run creates its folder, so that a run refused as a bad configuration
    can remove what it made (:func:`remove_empty_folders`) and nothing else.
    """
    missing = []
    path = Path(out).absolute()
    try:
        while not os.path.lexists(path) and path != path.parent:
            missing.append(path)
            path = path.parent
    except (OSError, ValueError):  # a path that cannot even be checked is refused later
        return []
    return missing


def remove_empty_folders(folders: Sequence[Path]) -> None:
    """Remove `folders` (deepest first, as :func:`missing_folders` lists them) while they are empty.

    A folder that is no longer empty (something else was put there meanwhile) stays, and so
    do its parents.
    """
    for folder in folders:
        try:
            os.rmdir(folder)
        except OSError:
            return


def check_output_folder(out: Path, *, rows: int, columns: int) -> None:
    """Check that `out` is (or can be made) a writable folder with room for the planned result.

    Raises
    ------
    ConfigError
        Naming the folder and the rule: not a folder, not writable, or too little free
        space for `rows` x `columns` (at most :data:`MAX_VALUE_BYTES` bytes a value).
    """
    out = Path(out)
    where = str(out)
    if out.exists() and not out.is_dir():
        raise ConfigError("is not a folder; the output folder must be a directory (created if missing)",
                          source=where)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the output folder ({exc.strerror or exc}); "
                          "the output folder must be a writable directory", source=where) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ConfigError("the output folder is not writable; it must be a writable directory",
                          source=where)
    needed = estimated_result_bytes(rows=rows, columns=columns) + MANIFEST_RESERVE_BYTES
    free = shutil.disk_usage(out).free
    if free < needed:
        raise ConfigError(
            f"the planned result needs up to {needed / 1e6:.1f} MB ({rows} rows x {columns + 1} "
            f"columns, at most {MAX_VALUE_BYTES} bytes a value, and 1 MB for run.json) but "
            f"{free / 1e6:.1f} MB are free; the output folder must have room for the planned "
            "result (record fewer variables, or a longer output_interval)", source=where)


class OutputLock:
    """An advisory lock (``fcntl.flock``) on an output folder: one run writes there at a time.

    The lock is held on the file :data:`LOCK_NAME` in the folder, which holds the owner's
    pid and command.  The kernel drops the lock when the process ends, however it ends
    (SIGKILL included), so a stale file never blocks a later run.  The file itself stays,
    unless :meth:`release` is asked to remove it (a run refused as a bad configuration
    removes the lock file it created).

    Parameters
    ----------
    out : Path
        The output folder (it must exist).
    command : sequence of str, optional
        Written into the lock file, for the message another run shows.
    """

    def __init__(self, out: Path, *, command: Sequence[str] | None = None):
        self.path = Path(out) / LOCK_NAME
        self.command = list(command) if command is not None else None
        self._fd: int | None = None
        #: whether this lock made the lock file (only then may it remove it)
        self.created = False

    def acquire(self) -> "OutputLock":
        """Take the lock, or raise ConfigError naming the process that holds it."""
        # a lock file can be removed by the run holding it (release(remove=True)): a lock taken
        # on a file that is no longer the one at the path guards nothing, so take it again
        for _ in range(100):
            fd, created = self._open_and_lock()
            try:
                if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                    break
            except OSError:
                pass
            os.close(fd)
        else:
            raise ConfigError(f"cannot lock {LOCK_NAME}: it is removed and made again as fast as it is locked",
                              source=str(self.path.parent))
        self.created = created
        owner = {"pid": os.getpid(), "command": self.command,
                 "started_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(owner) + "\n").encode("utf-8"), 0)
        self._fd = fd
        return self

    def _open_and_lock(self) -> tuple[int, bool]:
        created = False
        try:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
                created = True
            except FileExistsError:
                fd = os.open(self.path, os.O_RDWR | os.O_CLOEXEC)
        except OSError as exc:
            raise ConfigError(f"cannot create the lock file {LOCK_NAME} ({exc.strerror or exc}); "
                              "the output folder must be a writable directory",
                              source=str(self.path.parent)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            owner = _read_lock_owner(fd)
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise ConfigError(f"cannot lock {LOCK_NAME} ({exc.strerror or exc})",
                                  source=str(self.path.parent)) from None
            raise ConfigError(
                f"another run is writing to this output folder ({owner}); one run per output "
                f"folder at a time (advisory lock on {LOCK_NAME}): wait for it, or choose another --out",
                source=str(self.path.parent)) from None
        return fd, created

    def release(self, *, remove: bool = False) -> None:
        """Empty the lock file and drop the lock (idempotent).

        With `remove`, a lock file that this lock created is removed (while still held, so
        that no other run locks the removed file; :meth:`acquire` checks for that too).
        """
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if remove and self.created:
                self.path.unlink(missing_ok=True)
            else:
                os.ftruncate(fd, 0)
        except OSError:
            pass
        finally:
            os.close(fd)  # closing drops the flock

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.release()


def _read_lock_owner(fd: int) -> str:
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        owner = json.loads(text)
        pid = owner["pid"]
        command = " ".join(owner.get("command") or ())
        since = owner.get("started_at")
        return f"pid {pid}" + (f", since {since}" if since else "") + (f": {command}" if command else "")
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that left no pid in the lock file"
