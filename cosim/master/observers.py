"""Observers: they only read.  A time-series recorder and a progress bar.

The :class:`~cosim.master.execution.Execution` calls, in this order::

    observer.started(columns=..., sample_count=..., system=...)   # after initialisation
    observer.sampled(step, time, values)     # at t0 and after every output interval
    observer.finished(steps=..., completed=..., error=...)        # always, also on failure

``values`` is the execution's row buffer (float64, one entry per recorded
column): copy it to keep it.  ``time`` is the time after the step (s) and
``step`` the number of base steps taken so far.
"""
from __future__ import annotations

import sys
from typing import Sequence

import numpy as np

__all__ = ["Observer", "TimeSeriesRecorder", "ProgressBar"]


class Observer:
    """Base class with do-nothing hooks; subclass and override what you need."""

    def started(self, *, columns: Sequence[str], sample_count: int, system) -> None:
        """Called once after initialisation; `sample_count` is the planned number of samples."""

    def sampled(self, step: int, time: float, values: np.ndarray) -> None:
        """Called at t0 and after every output interval with the recorded values (read-only)."""

    def finished(self, *, steps: int, completed: bool, error: BaseException | None) -> None:
        """Called once when the run ends, whether it completed or not."""


class TimeSeriesRecorder(Observer):
    """Keeps every sample in memory; :attr:`data` is a structured array.

    The structured array has a float64 field ``time`` (s) and one float64 field per
    recorded ``instance.variable`` (Integer and Boolean values as floats).  Storage grows
    as samples arrive (at most :attr:`INITIAL_ROWS` rows at first, then doubling), so a
    run planned for far more samples than memory holds fails only if it gets there, and
    an interrupted one costs what it recorded.
    """

    #: rows allocated at the start, at most (then the storage doubles when full)
    INITIAL_ROWS = 65536

    def __init__(self):
        self.columns: tuple[str, ...] = ()
        self._values = np.zeros((0, 1))
        self._count = 0
        self._planned = 0

    def started(self, *, columns, sample_count, system) -> None:
        self.columns = tuple(columns)
        self._planned = sample_count
        self._values = np.empty((max(1, min(sample_count, self.INITIAL_ROWS)), len(self.columns) + 1))
        self._count = 0

    def sampled(self, step, time, values) -> None:
        if self._count == self._values.shape[0]:
            # double, but not past the planned count while it is still ahead (an early end or
            # a forced last sample can add one row past the plan)
            rows = self._values.shape[0]
            grown = min(2 * rows, self._planned) if self._planned > rows else rows + max(1, rows // 2)
            bigger = np.empty((grown, self._values.shape[1]))
            bigger[:rows] = self._values
            self._values = bigger
        row = self._values[self._count]
        row[0] = time
        row[1:] = values
        self._count += 1

    @property
    def capacity(self) -> int:
        """Rows allocated so far."""
        return self._values.shape[0]

    @property
    def sample_count(self) -> int:
        return self._count

    @property
    def data(self) -> np.ndarray:
        """The samples so far, shape (sample_count,), fields ``time`` and the columns."""
        dtype = np.dtype([(name, np.float64) for name in ("time", *self.columns)])
        out = np.empty(self._count, dtype=dtype)
        for i, name in enumerate(dtype.names):
            out[name] = self._values[:self._count, i]
        return out


class ProgressBar(Observer):
    """A tqdm progress bar on stderr, in simulated seconds.

    Parameters
    ----------
    enabled : bool or None
        True: always; False: never; None: only when stderr is a terminal.
    """

    def __init__(self, *, enabled: bool | None = None):
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._bar = None
        self._start = 0.0
        self._shown = 0.0

    def started(self, *, columns, sample_count, system) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        self._start = system.start_time
        self._shown = 0.0
        self._bar = tqdm(total=system.stop_time - system.start_time, unit="s", unit_scale=False,
                         file=sys.stderr, desc="co-simulation", leave=True,
                         bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s [{elapsed}<{remaining}]")

    def sampled(self, step, time, values) -> None:
        if self._bar is not None:
            done = time - self._start
            self._bar.update(done - self._shown)
            self._shown = done

    def finished(self, *, steps, completed, error) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
