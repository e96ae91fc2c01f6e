"""What a worker does with one run: cache the FMUs by content, co-simulate, compute the row.

This module is imported inside the Dask worker processes.  It needs no shared file
system: the FMUs arrive as bytes, keyed by their sha256, and each worker writes them once
into its own cache directory (:func:`cached_fmu`).
"""
from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ..experiments.metrics import joint_metrics
from ..experiments.summary import TRACKING_FRACTION
from ..master.api import simulate
from ..master.description import SystemDescription
from ..master.loading import system_from_dict
from .spec import METRIC_UNITS

__all__ = ["JOINTS", "RunTask", "RunOutcome", "metric_column", "execute_run", "outcome_from_result",
           "cached_fmu", "CrashWorker", "STATUS_COMPLETED", "STATUS_FAILED",
           "STATUS_WORKER_DIED", "STATUS_ERROR", "STATUS_INTERRUPTED"]

#: the joints whose metrics are computed (q1, q2)
JOINTS = (1, 2)

STATUS_COMPLETED = "completed"      # reached the stop time
STATUS_FAILED = "failed"            # the co-simulation stopped: an FMU error, a divergence
STATUS_WORKER_DIED = "worker_died"  # the worker process died, on the retry too
STATUS_ERROR = "error"              # the task raised outside the co-simulation (a bug, a broken cache)
STATUS_INTERRUPTED = "interrupted"  # Ctrl-C reached the worker: not a result, never written

#: the column of the worse joint's error after the settle time relative to its reference amplitude
FRACTION_COLUMN = "error_fraction_after_settle [1]"
#: the column saying whether a run met the paper job's tracking bound (fraction < TRACKING_FRACTION)
BOUND_COLUMN = "meets_tracking_bound"
#: the time the run reached
END_COLUMN = "t_end [s]"


def metric_column(metric: str, joint: int) -> str:
    """``<metric>_q<j> [<unit>]``, e.g. ``ise_q1 [rad2 s]``."""
    return f"{metric}_q{joint} [{METRIC_UNITS[metric]}]"


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run, except the FMUs' bytes.

    Attributes
    ----------
    run : int
    values : tuple of (str, value)
        The start values of this run (``instance.variable``).
    config : dict
        The base system as :meth:`SystemDescription.to_dict` without FMU paths.
    source : str or None
        The system's file, for messages.
    fmus : dict
        ``{instance: sha256}``; the bytes travel separately (scattered once per worker).
    settle_time : float
        s.
    metrics : tuple of str
    keep_trace : bool
        Return the recorded samples with the outcome.
    fault : callable or None
        Test hook ``fault(run)`` called before the co-simulation (see :class:`CrashWorker`).
    """

    run: int
    values: tuple[tuple[str, Any], ...]
    config: dict
    source: str | None
    fmus: dict
    settle_time: float
    metrics: tuple[str, ...]
    keep_trace: bool = False
    fault: Callable[[int], None] | None = None


@dataclass(frozen=True, eq=False)
class RunOutcome:
    """One row of runs.csv and, optionally, the run's samples.

    Attributes
    ----------
    run : int
    status : str
        :data:`STATUS_COMPLETED`, :data:`STATUS_FAILED`, :data:`STATUS_WORKER_DIED` or
        :data:`STATUS_ERROR`.
    reason : str
        Why it did not complete (empty when it did).
    columns : dict
        ``t_end [s]``, the metric columns, the bound columns (NaN/empty unless completed).
    trace : structured ndarray or None
    wall_time : float
        s spent in the worker on this run (FMU cache and co-simulation).
    cpu_time : float
        CPU s of the worker thread in that time; less than `wall_time` by the time the run
        waited for a core (other processes on the machine).
    """

    run: int
    status: str
    reason: str
    columns: dict
    trace: np.ndarray | None = None
    wall_time: float = math.nan
    cpu_time: float = math.nan


def _cache_dir() -> Path:
    try:
        from distributed import get_worker

        return Path(get_worker().local_directory) / "rnfc-fmus"
    except (ImportError, ValueError):  # not inside a Dask worker (e.g. a serial check)
        return Path(tempfile.gettempdir()) / f"rnfc-fmus-{os.getuid() if hasattr(os, 'getuid') else 0}"


_VERIFIED: dict[str, Path] = {}


def cached_fmu(sha256: str, payload: bytes, *, directory: Path | None = None) -> Path:
    """The path of the FMU with content `payload` in this worker's cache, written once.

    Parameters
    ----------
    sha256 : str
        The expected hex digest of `payload`; a mismatch raises ValueError (a corrupt transfer).
    payload : bytes
        The FMU file.
    directory : Path, optional
        Cache directory (default: the Dask worker's local directory).
    """
    if sha256 in _VERIFIED and _VERIFIED[sha256].is_file():
        return _VERIFIED[sha256]
    if hashlib.sha256(payload).hexdigest() != sha256:
        raise ValueError(f"FMU content does not match its sha256 {sha256}")
    folder = directory if directory is not None else _cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{sha256}.fmu"
    # once per process, the cached file is checked by its hash (a few ms), not trusted by its name
    if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != sha256:
        handle, tmp_name = tempfile.mkstemp(prefix=f".{sha256}.", suffix=".tmp", dir=folder)
        with os.fdopen(handle, "wb") as stream:
            stream.write(payload)
        os.replace(tmp_name, path)  # atomic: a concurrent worker sees the whole file or none
    _VERIFIED[sha256] = path
    return path


def _one_line(text: str) -> str:
    return " / ".join(line.strip() for line in str(text).splitlines() if line.strip())


def outcome_from_result(run: int, result, system: SystemDescription, *, settle_time: float,
                        metrics, keep_trace: bool = False) -> RunOutcome:
    """The row of a finished :func:`cosim.simulate` result.

    The metrics are those of ``rnfc-cosim paper`` (:func:`cosim.experiments.metrics.joint_metrics`)
    per joint; a run that did not complete gets NaN metrics (a partial ISE would look
    better than a finished one) and its reason.  The bound is the paper job's claim 2:
    ``max |e_j|`` after the settle time below ``TRACKING_FRACTION`` of the reference
    amplitude ``max |qd_j|`` for both joints.
    """
    data = result.data
    completed = bool(result.completed)
    columns: dict[str, Any] = {END_COLUMN: float(data["time"][-1]) if len(data) else math.nan}
    controller_step = system.step_size * system.instance("controller").step_multiple
    fractions = []
    for joint in JOINTS:
        numbers = (joint_metrics(data, joint=joint, controller_step=controller_step, settle_time=settle_time)
                   if completed else None)
        for metric in metrics:
            columns[metric_column(metric, joint)] = getattr(numbers, metric) if completed else math.nan
        if completed:
            amplitude = float(np.max(np.abs(np.asarray(data[f"controller.qd{joint}"], dtype=float))))
            fractions.append(numbers.max_abs_error_after_settle / amplitude if amplitude > 0 else math.inf)
    fraction = max(fractions) if fractions else math.nan
    columns[FRACTION_COLUMN] = fraction
    columns[BOUND_COLUMN] = (bool(fraction < TRACKING_FRACTION) if completed and not math.isnan(fraction)
                             else None)
    status = (STATUS_COMPLETED if completed else
              STATUS_INTERRUPTED if getattr(result, "interrupted", False) else STATUS_FAILED)
    return RunOutcome(run=run, status=status,
                      reason="" if completed else _one_line(result.error or "did not complete"),
                      columns=columns, trace=data if keep_trace else None, wall_time=result.wall_time)


def execute_run(task: RunTask, fmu_payloads: Mapping[str, bytes]) -> RunOutcome:
    """Co-simulate one run through the master and return its row (runs on a worker).

    Parameters
    ----------
    task : RunTask
    fmu_payloads : mapping
        ``{sha256: bytes}`` of every FMU the system runs.
    """
    started, cpu_started = time.perf_counter(), time.thread_time()
    if task.fault is not None:
        task.fault(task.run)
    config = {**task.config, "instances": {name: dict(entry) for name, entry in task.config["instances"].items()}}
    for instance, sha256 in task.fmus.items():
        config["instances"][instance]["fmu"] = str(cached_fmu(sha256, fmu_payloads[sha256]))
    system = system_from_dict(config, source=task.source)
    system = system.with_parameters(dict(task.values), key=f"run {task.run}")
    result = simulate(system, progress=False)
    outcome = outcome_from_result(task.run, result, system, settle_time=task.settle_time,
                                  metrics=task.metrics, keep_trace=task.keep_trace)
    return RunOutcome(run=outcome.run, status=outcome.status, reason=outcome.reason, columns=outcome.columns,
                      trace=outcome.trace, wall_time=time.perf_counter() - started,
                      cpu_time=time.thread_time() - cpu_started)


def dask_setup(worker) -> None:
    """Dask preload hook of the local cluster's workers: ignore SIGINT.

    A Ctrl-C in a terminal reaches the whole process group, the worker processes too.
    The client handles it (cancels, writes, closes the cluster, which ends the workers);
    the workers must not die of it first, with tracebacks of their event loops.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ----------------------------------------------------------------------------- fault injection (tests)

@dataclass(frozen=True)
class CrashWorker:
    """Test hook: runs that kill their worker process (``os._exit``), to test the retry path.

    Parameters
    ----------
    marker_dir : str
        Each first attempt of a run in `once` leaves a marker file here, so its retry (on
        any worker of the same machine) runs normally.
    once : tuple of int
        Runs whose first attempt kills the worker.
    always : tuple of int
        Runs whose every attempt kills the worker.
    """

    marker_dir: str
    once: tuple[int, ...] = ()
    always: tuple[int, ...] = ()

    def __call__(self, run: int) -> None:
        if run in self.always or run in self.once:
            with open(Path(self.marker_dir) / f"attempts-{run}", "a") as stream:
                stream.write("x")  # one character per attempt
        if run in self.always:
            os._exit(70)
        if run in self.once:
            marker = Path(self.marker_dir) / f"crashed-{run}"
            if not marker.exists():
                marker.touch()
                os._exit(70)
