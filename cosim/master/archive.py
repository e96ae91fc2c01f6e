"""The FMU archive: what the master accepts from a ZIP file before it extracts or loads it.

An FMU is a ZIP archive whose code the master runs.  Before anything is loaded:

* every member name must be a relative path that stays inside the archive (no
  absolute names, no ``..``, no backslashes, no drive letters such as ``C:``, no NUL);
* every member's CRC-32 must match its data;
* the declared sizes of the members must add up to at most the configured cap
  (``[limits] max_extracted_bytes``, default :data:`DEFAULT_MAX_EXTRACTED_BYTES`);
* the ``modelIdentifier`` must be a plain file name, and the shared library it names
  must resolve to a file inside the extraction folder.

:func:`check_archive` does the first three when the system description is read;
:func:`extract_archive` extracts with the same rules again (the file may have changed,
and a member's data is never written past its declared size), and
:func:`library_path` checks the library before fmpy's ``dlopen``.  Every violation
is a :class:`~cosim.master.errors.ConfigError` naming the file and the rule.
"""
from __future__ import annotations

import os
import re
import shutil
import zipfile
import zlib
from pathlib import Path

from .errors import ConfigError

__all__ = ["DEFAULT_MAX_EXTRACTED_BYTES", "MAX_EXTRACTED_BYTES_KEY", "unsafe_member_reason",
           "check_archive", "check_model_identifier", "extract_archive", "library_path"]

#: default cap on the bytes one FMU may extract to (1 GiB; this project's FMUs take < 1 MB)
DEFAULT_MAX_EXTRACTED_BYTES = 1 << 30

#: the configuration key that sets the cap
MAX_EXTRACTED_BYTES_KEY = "limits.max_extracted_bytes"

_DRIVE = re.compile(r"^[A-Za-z]:")
_CHUNK = 1 << 20


def unsafe_member_reason(name: str) -> str | None:
    """Why the archive member `name` may not be extracted, or None when it is safe.

    A safe name is a relative POSIX path whose parts are neither ``..`` nor empty
    (a trailing ``/`` marks a directory).
    """
    if "\x00" in name:
        return "contains a NUL byte"
    if "\\" in name:
        return "contains a backslash (FMI archives use '/')"
    if name.startswith("/"):
        return "is an absolute path"
    if _DRIVE.match(name):
        return "starts with a drive letter"
    parts = name.rstrip("/").split("/")
    if any(part == ".." for part in parts):
        return "contains '..'"
    if not name.rstrip("/") or any(part == "" for part in parts):
        return "has an empty path component"
    return None


def check_model_identifier(identifier: str, *, path: Path, source: str | None,
                           key: str | None) -> None:
    """Raise unless the co-simulation ``modelIdentifier`` is a plain file name.

    FMI 2.0 (sec. 2.2.1) makes it the name of the shared library in ``binaries/<platform>/``;
    a value with a path in it would make the master load a library from elsewhere.
    """
    reason = None
    if not identifier:
        reason = "is empty"
    elif "\x00" in identifier:
        reason = "contains a NUL byte"
    elif "/" in identifier or "\\" in identifier:
        reason = "contains a path separator"
    elif identifier in (".", "..") or identifier.startswith("."):
        reason = "starts with '.'"
    elif ":" in identifier:
        reason = "contains ':'"
    if reason is not None:
        raise ConfigError(f"'{path}': modelIdentifier {identifier!r} {reason}; it must be a "
                          "plain file name (the shared library binaries/<platform>/"
                          "<modelIdentifier>.so inside the FMU)", source=source, key=key)


def _limit_message(path: Path, total: int, limit: int) -> str:
    return (f"'{path}' extracts to {total} bytes, more than {MAX_EXTRACTED_BYTES_KEY} = "
            f"{limit}; raise [limits] max_extracted_bytes if the FMU is genuine")


def check_archive(path: Path, archive: zipfile.ZipFile, *, max_extracted_bytes: int,
                  source: str | None, key: str | None) -> int:
    """Check member names, the declared extracted size and every CRC; return that size (bytes).

    The names and sizes come from the central directory, so a bomb is refused before
    any of it is decompressed; the CRCs are checked by reading every member once.
    """
    total = 0
    for info in archive.infolist():
        reason = unsafe_member_reason(info.filename)
        if reason is not None:
            raise ConfigError(f"'{path}': archive member {info.filename!r} {reason}; FMU "
                              "members must be relative paths inside the archive",
                              source=source, key=key)
        total += info.file_size
    if total > max_extracted_bytes:
        raise ConfigError(_limit_message(path, total, max_extracted_bytes), source=source, key=key)
    try:
        bad = archive.testzip()
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, OSError) as exc:
        raise ConfigError(f"'{path}': the archive is damaged: {exc}", source=source, key=key) from None
    if bad is not None:
        raise ConfigError(f"'{path}': archive member {bad!r} fails its CRC-32 check (the FMU "
                          "is damaged)", source=source, key=key)
    return total


def extract_archive(path: Path, target: Path, *, max_extracted_bytes: int) -> None:
    """Extract the FMU at `path` into the new folder `target`, by the rules of this module.

    No member is written outside `target`, no more than its declared size is written
    (zipfile stops there and checks the CRC), and the total stays within the cap.  On a
    violation `target` is removed and a ConfigError raised.
    """
    target = Path(target)
    target.mkdir(parents=True)
    root = target.resolve()
    written = 0
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                reason = unsafe_member_reason(info.filename)
                if reason is not None:
                    raise ConfigError(f"'{path}': archive member {info.filename!r} {reason}")
                destination = (root / info.filename).resolve()
                if destination != root and root not in destination.parents:
                    raise ConfigError(f"'{path}': archive member {info.filename!r} would be "
                                      f"written outside the extraction folder")
                if info.is_dir():
                    destination.mkdir(parents=True, exist_ok=True)
                    continue
                destination.parent.mkdir(parents=True, exist_ok=True)
                with archive.open(info) as member, open(destination, "xb") as out:
                    while True:
                        chunk = member.read(_CHUNK)
                        if not chunk:
                            break
                        written += len(chunk)
                        if written > max_extracted_bytes:
                            raise ConfigError(_limit_message(path, written, max_extracted_bytes))
                        out.write(chunk)
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
        shutil.rmtree(target, ignore_errors=True)
        raise ConfigError(f"'{path}': the archive is damaged: {exc}") from None
    except BaseException:
        shutil.rmtree(target, ignore_errors=True)
        raise


def library_path(unzip_dir: str | os.PathLike, model_identifier: str, *, fmu: Path) -> str:
    """The FMU's shared library for this platform, checked to lie inside `unzip_dir`.

    Raises
    ------
    ConfigError
        If the identifier is not a plain file name or the path leaves the folder
        (through a symbolic link, say).
    """
    from fmpy import platform, sharedLibraryExtension

    check_model_identifier(model_identifier, path=fmu, source=None, key=None)
    root = Path(unzip_dir).resolve()
    candidate = (root / "binaries" / platform / (model_identifier + sharedLibraryExtension)).resolve()
    if root not in candidate.parents:
        raise ConfigError(f"'{fmu}': the shared library of modelIdentifier {model_identifier!r} "
                          f"resolves to {candidate}, outside the extraction folder; refusing to load it")
    return str(candidate)
