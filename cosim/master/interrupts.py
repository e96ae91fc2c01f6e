"""Deferring signals: a Ctrl-C (or SIGTERM, SIGHUP) asks the run to stop at a safe point.

The master takes such a signal between phases (after instantiation, after
initialisation) and between base steps, never inside an FMU, and ignores further ones
until the files are written; see :class:`DeferredInterrupts` and docs/running.md.  A
command line keeps ignoring them until its process is gone (:func:`hold_until_exit`,
:func:`defer_until_exit`).
"""
from __future__ import annotations

import atexit
import logging
import os
import signal
import threading
from typing import Sequence

__all__ = ["DeferredInterrupts", "is_default_handler", "terminate_as_ctrl_c", "hold_until_exit",
           "defer_until_exit", "EXIT_SIGNALS"]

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


#: the signals a command line defers until its process is gone (those the commands take as Ctrl-C)
EXIT_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

#: set by :func:`hold_until_exit`: a guard that took a signal keeps deferring until the process ends
_hold_until_exit = [False]


def _note_while_exiting(signum, frame) -> None:
    # os.write, not logging: this may run while the interpreter shuts down (atexit handlers)
    name = signal.Signals(signum).name
    try:
        os.write(2, f"{name}: the process is exiting; ignored (Ctrl-\\ ends it at once)\n".encode())
    except OSError:
        pass


def hold_until_exit() -> None:
    """For a process that is a command line: a guard that took a signal keeps deferring to the end.

    Once a signal has asked a command to stop, the process only writes what it has and exits,
    atexit clean-up included (the extraction folder, the FMUs' libraries): a second signal then
    must not end it by the signal, nor raise KeyboardInterrupt inside an atexit handler.  So the
    outermost :class:`DeferredInterrupts` that took a signal leaves, on exit, a handler that notes
    further ones on stderr and ignores them, instead of the default.  Not for a library's callers
    (a script, a notebook, the tests): only the command line's entry point calls this.
    """
    if not _hold_until_exit[0]:
        # registered first, so it runs last of the atexit handlers (see _ignore_while_finalizing)
        atexit.register(_ignore_while_finalizing)
    _hold_until_exit[0] = True


def _ignore_while_finalizing() -> None:
    """The last atexit handler: the signals that are only noted now are ignored.

    After the atexit handlers the interpreter resets every signal with a Python handler to the
    operating system's default (CPython's signal finalisation), so a signal in the last
    milliseconds of the exit would end the process by the signal after all (exit status -2 for
    a second Ctrl-C that came 20 ms after the first, measured). Ignored signals stay ignored.
    """
    for number in EXIT_SIGNALS:
        if signal.getsignal(number) is _note_while_exiting:
            signal.signal(number, signal.SIG_IGN)


def defer_until_exit(signals: Sequence[int] = EXIT_SIGNALS) -> None:
    """From now until the process is gone, note and ignore `signals` (those with a default handling).

    For a command line whose command has ended: what is left is the exit, atexit clean-up
    included, which a signal would interrupt with a traceback or end by the signal.  Main
    thread only.
    """
    for number in signals:
        if is_default_handler(number):
            signal.signal(number, _note_while_exiting)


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
        stack = self._active()
        if stack and stack[-1] is self:
            stack.pop()
        # a command line stopping for a signal keeps deferring them until it is gone
        keep = _hold_until_exit[0] and not stack and self.pending.signal is not None
        for number, previous in self._previous.items():
            signal.signal(number, _note_while_exiting if keep else previous)
        self._previous.clear()

    @classmethod
    def _active(cls) -> list:
        if not hasattr(cls._threads, "stack"):
            cls._threads.stack = []
        return cls._threads.stack
