"""Shared pytest fixtures and the CI guard."""
from __future__ import annotations

import os
import signal

import pytest

#: the values of the environment variable CI that mean "this is a CI run" (case-insensitive)
CI_VALUES = ("true", "1")


def running_in_ci() -> bool:
    """Whether the tests run under CI: the environment variable CI is ``true`` or ``1``.

    Under CI, a test whose system requirement is missing (valgrind, ecospy's libtbb12) fails
    instead of skipping, because ``.ci/run`` installs them.  Any other value, ``CI=false``
    or ``CI=0`` included, and an unset CI mean a local run.
    """
    return os.environ.get("CI", "").strip().lower() in CI_VALUES


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory):
    """Both project FMUs, freshly built once per test session.

    Returns a dict ``{"PendulumPlant": Path, "RNFCController": Path}``.
    """
    from cosim.fmus.build import build_fmus

    out = tmp_path_factory.mktemp("fmus")
    return build_fmus(out, force=True)


def pytest_configure(config):
    """Give the test process (and so its children) Python's own SIGINT handling.

    A shell starts background jobs with SIGINT ignored, and Python then installs no
    KeyboardInterrupt handler; the Ctrl-C tests would then pass or fail by how the suite
    was started rather than by what the code does.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
