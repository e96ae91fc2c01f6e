"""Deferring signals: a Ctrl-C (or SIGTERM, SIGHUP) asks the run to stop at a safe point.

The master takes such a signal between phases (after instantiation, after
initialisation) and between base steps, never inside an FMU, and ignores further ones
until the files are written; see :class:`DeferredInterrupts` and docs/running.md.
"""
from __future__ import annotations

import logging
import signal
import threading
from typing import Sequence

__all__ = ["DeferredInterrupts", "is_default_handler", "terminate_as_ctrl_c"]

_log = logging.getLogger(__name__)


class _Pending:
    """The signal that asked the run to stop (None: none yet), shared by nested guards."""

    __slots__ = ("signal",)

    def __init__(self):
        self.signal: int | None = None


def is_default_handler(number: int) -> bool:
    """Whether signal `number` still has a default handling that a guard may take over.

    That is Python's KeyboardInterrupt handler (SIGINT's default, and what the command line
    gives SIGTERM and SIGHUP, see :func:`terminate_as_ctrl_c`) or, for any signal but
    SIGINT, the operating system's default action.  An ignored signal or a handler of the
    application's own is left alone.
    """
    current = signal.getsignal(number)
    return current is signal.default_int_handler or (number != signal.SIGINT and current is signal.SIG_DFL)


def terminate_as_ctrl_c() -> None:
    """Make SIGTERM and SIGHUP raise KeyboardInterrupt, as Ctrl-C does (the command line's choice).

    ``kill PID``, a batch system's time limit and a closed terminal then stop any command
    the way Ctrl-C does: what finished is written and the manifest says "interrupted",
    instead of the process ending with a manifest that still says "running".  Signals that
    are ignored or have a handler already are left alone.  Main thread only.
    """
    for number in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(number) is signal.SIG_DFL:
            signal.signal(number, signal.default_int_handler)


class DeferredInterrupts:
    """While active, the listed signals ask the run to stop instead of stopping it at once.

    FMUs made with pythonfmu run in this interpreter: a KeyboardInterrupt raised while one
    of them executes (instantiation imports its modules, a step runs its code) surfaces
    inside the FMU and comes back as fmi2Fatal, so the run would be reported as an FMU
    failure and that FMU could be neither terminated nor safely freed.  A signal received
    while a guard is active only records itself; :meth:`check`, called by the master
    between phases and between base steps, raises KeyboardInterrupt from the master's own
    code.  Further signals are noted and ignored, so that nothing interrupts the writing
    of results (Ctrl-\\, SIGQUIT, still ends the process at once).

    Guards nest: an inner guard shares the outer one's request, so that a signal deferred
    by :func:`~cosim.master.api.run_to_directory` (SIGINT, SIGTERM, SIGHUP) stops the
    execution's loop.  Only a signal whose handler is the default (Python's
    ``default_int_handler`` for SIGINT, ``SIG_DFL`` otherwise) is taken over, and only in
    the main thread: a handler the caller installed (a notebook's, say) is left alone.

    Parameters
    ----------
    signals : sequence of signal numbers
        The signals to defer; SIGINT by default.
    """

    _threads = threading.local()  # per thread: the stack of active guards

    def __init__(self, signals: Sequence[int] = (signal.SIGINT,)):
        self.signals = tuple(signals)
        self.pending = _Pending()
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "DeferredInterrupts":
        stack = self._active()
        if stack:
            self.pending = stack[-1].pending
        stack.append(self)
        if threading.current_thread() is threading.main_thread():
            for number in self.signals:
                if is_default_handler(number):
                    self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.pending.signal is None:
            self.pending.signal = signum
            _log.warning("%s: stopping after this step; the results so far are kept", name)
        else:
            _log.warning("%s: already stopping (the results are being written); "
                         "Ctrl-\\ (SIGQUIT) ends the process at once", name)

    @property
    def requested(self) -> bool:
        """Whether a deferred signal asked the run to stop."""
        return self.pending.signal is not None

    @property
    def signal_name(self) -> str | None:
        """The name of the signal that asked the run to stop (``SIGINT``, ...), or None."""
        return None if self.pending.signal is None else signal.Signals(self.pending.signal).name

    def check(self) -> None:
        """Raise KeyboardInterrupt if a deferred signal asked the run to stop."""
        if self.pending.signal is not None:
            raise KeyboardInterrupt(self.signal_name)

    def __exit__(self, exc_type, exc, tb) -> None:
        for number, previous in self._previous.items():
            signal.signal(number, previous)
        self._previous.clear()
        stack = self._active()
        if stack and stack[-1] is self:
            stack.pop()

    @classmethod
    def _active(cls) -> list:
        if not hasattr(cls._threads, "stack"):
            cls._threads.stack = []
        return cls._threads.stack
