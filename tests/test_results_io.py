"""Atomic result writing: complete files with ordinary permissions, no temporary left behind."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from cosim.master.results import atomic_write_bytes


def test_atomic_write_gives_the_mode_of_a_plain_open(tmp_path):
    previous = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "result.csv", b"time\n0\n")
        with open(tmp_path / "plain.csv", "wb") as stream:
            stream.write(b"x")
    finally:
        os.umask(previous)
    mode = stat.S_IMODE(os.stat(tmp_path / "result.csv").st_mode)
    assert mode == stat.S_IMODE(os.stat(tmp_path / "plain.csv").st_mode) == 0o644
    assert (tmp_path / "result.csv").read_bytes() == b"time\n0\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.csv", "result.csv"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "run.json"
    target.write_bytes(b"old")

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]


def test_atomic_write_never_sets_the_umask(tmp_path, monkeypatch):
    # os.umask sets the process-wide mask: for a moment every other thread would create its
    # files with mode 0666 (the mask 0); the mode must come from the kernel applying the umask
    def no_umask(mask):
        raise AssertionError(f"os.umask({mask:#o}) called")

    previous = os.umask(0o027)
    try:
        monkeypatch.setattr(os, "umask", no_umask)
        atomic_write_bytes(tmp_path / "run.json", b"{}\n")
    finally:
        monkeypatch.undo()
        os.umask(previous)
    assert stat.S_IMODE(os.stat(tmp_path / "run.json").st_mode) == 0o640


def test_atomic_write_and_the_result_stream_sync_the_folder_after_the_rename(tmp_path, monkeypatch):
    import numpy as np

    from cosim.master.results import ResultStream

    synced = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        synced.append(("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file", os.fstat(fd).st_ino))
        real_fsync(fd)

    def replace(source, target):
        synced.append(("rename", None))
        real_replace(source, target)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    atomic_write_bytes(tmp_path / "run.json", b"{}\n")
    folder = os.stat(tmp_path).st_ino
    assert [kind for kind, _ in synced] == ["file", "rename", "folder"] and synced[-1][1] == folder
    synced.clear()
    stream = ResultStream(tmp_path / "result.csv", columns=("a.x",))
    stream.open()
    stream.sampled(0, 0.0, np.array([1.0]))
    stream.close()
    assert [kind for kind, _ in synced] == ["file", "rename", "folder"] and synced[-1][1] == folder


def test_run_json_records_the_versions_of_the_modules_that_ran():
    """The imported module's own ``__version__`` (no importlib.metadata, 30 ms of every run's
    start-up); the installed distribution's when the module is not imported; None when neither is."""
    from importlib import metadata

    import cosim
    from cosim.master import results

    assert results._version("numpy", "numpy") == np.__version__
    assert results._version("rnfc-cosim", "cosim") == cosim.__version__
    assert results._version("rnfc-cosim", "not_imported_module_xyz") == metadata.version("rnfc-cosim")
    assert results._version("no-such-distribution-xyz", "not_imported_module_xyz") is None
