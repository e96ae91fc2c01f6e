"""Shared pytest fixtures."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def built_fmus(tmp_path_factory):
    """Both project FMUs, freshly built once per test session.

    Returns a dict ``{"PendulumPlant": Path, "RNFCController": Path}``.
    """
    from cosim.fmus.build import build_fmus

    out = tmp_path_factory.mktemp("fmus")
    return build_fmus(out, force=True)
