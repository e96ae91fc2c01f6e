"""Atomic result writing: complete files with ordinary permissions, no temporary left behind."""
from __future__ import annotations

import os
import stat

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
