"""preexec_fn for the children that tests signal: SIGINT, SIGTERM and SIGHUP back to their defaults.

A shell starts background jobs with SIGINT ignored, and ``nohup`` starts its command with
SIGHUP ignored; children inherit both, and the commands leave an ignored signal alone (by
design: a user's ``nohup`` stays in force).  A test that signals a child would then pass or
fail by how the suite was started rather than by what the code does.
"""
from __future__ import annotations

import signal


def default_signals() -> None:
    """Run in the child between fork and exec: default dispositions for the signals the tests send."""
    for number in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(number, signal.SIG_DFL)
