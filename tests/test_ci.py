"""The CI guard and what .ci/run installs on a fresh machine."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import running_in_ci

CI_SCRIPT = Path(__file__).resolve().parents[1] / ".ci" / "run"


@pytest.mark.parametrize("value, expected", [("true", True), ("TRUE", True), ("1", True), (" true ", True),
                                             ("false", False), ("0", False), ("", False), ("yes", False),
                                             (None, False)])
def test_only_ci_true_or_1_counts_as_ci(monkeypatch, value, expected):
    if value is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", value)
    assert running_in_ci() is expected


def test_ci_installs_the_system_packages_the_tests_need():
    text = CI_SCRIPT.read_text(encoding="utf-8")
    # libtbb12 for ecospy, valgrind for test_fmu_exit.py and test_native_host.py, gcc and its
    # headers for the FMUs' launcher and the native host, binutils for nm/readelf
    for package in ("libtbb12", "valgrind", "gcc", "libc6-dev", "binutils"):
        assert re.search(rf"missing\+=\({re.escape(package)}\)", text), package
    update, install = text.find("apt-get update"), text.find("apt-get install")
    assert 0 <= update < install
    assert '"${missing[@]}"' in text[install:].splitlines()[0]
