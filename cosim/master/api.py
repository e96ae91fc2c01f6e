"""The Python API: run a system description and get the result as arrays, or as files.

>>> import cosim                                                     # doctest: +SKIP
>>> system = cosim.load_system("experiments/paper.toml")             # doctest: +SKIP
>>> result = cosim.simulate(system.with_parameters({"controller.rho": 0.08}))  # doctest: +SKIP
>>> result.data["plant.q1"]                                         # doctest: +SKIP
"""
from __future__ import annotations

import datetime
import logging
import time as _time
from pathlib import Path
from typing import Sequence

from .errors import SimulationError
from .execution import Execution
from .observers import Observer, ProgressBar, TimeSeriesRecorder
from .results import MANIFEST_FORMAT, SimulationResult, manifest, write_csv, write_manifest
from .description import SystemDescription

__all__ = ["simulate", "run_to_directory"]

_log = logging.getLogger(__name__)


def simulate(system: SystemDescription, *, observers: Sequence[Observer] = (),
             progress: bool | None = False) -> SimulationResult:
    """Co-simulate `system` and return the recorded samples.

    An FMU failure (status error, fatal or discard) or Ctrl-C stops the run; every
    instance is still terminated (where FMI allows) and freed, and the result holds
    the samples up to the last output point reached, with ``completed=False`` and the
    reason in ``error``.  Configuration problems were caught when `system` was built.

    Parameters
    ----------
    system : SystemDescription
    observers : sequence of Observer
        Extra observers, told after the built-in recorder.
    progress : bool or None
        Progress bar on stderr: True always, False never, None when stderr is a terminal.

    Returns
    -------
    SimulationResult
    """
    recorder = TimeSeriesRecorder()
    chain = [recorder, *observers]
    if progress is not False:
        chain.append(ProgressBar(enabled=None if progress is None else True))
    started_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    start = _time.perf_counter()
    error: SimulationError | None = None
    interrupted = False
    execution = Execution(system, observers=chain)
    try:
        execution.open()
        execution.initialize()
        execution.run()
    except SimulationError as exc:
        error = exc
        _log.info("%s", exc)
    except KeyboardInterrupt:
        interrupted = True
        error = SimulationError("interrupted (KeyboardInterrupt)", time=execution.time)
        _log.info("%s", error)
    finally:
        execution.close(error)
    wall_time = _time.perf_counter() - start
    if not recorder.columns:  # failed before the first sample: empty, with the planned columns
        recorder.started(columns=system.recorded_variables(), sample_count=0, system=system)
    return SimulationResult(data=recorder.data, completed=execution.finished and error is None,
                            error=error, steps=execution.step_index, wall_time=wall_time,
                            system=system, interrupted=interrupted, started_at=started_at)


def run_to_directory(system: SystemDescription, out_dir: str | Path, *,
                     observers: Sequence[Observer] = (), progress: bool | None = False,
                     command: Sequence[str] | None = None) -> SimulationResult:
    """:func:`simulate`, then write ``result.csv`` and ``run.json`` into `out_dir` atomically.

    The files are written also when the run failed or was interrupted; ``run.json``
    then says ``"completed": false, "partial": true`` and gives the error.  While the
    run goes on, ``run.json`` says ``"status": "running"`` and there is no ``result.csv``,
    so a process that dies mid-run never leaves an earlier run's files looking current.

    Parameters
    ----------
    command : sequence of str, optional
        The command line, recorded in run.json.
    """
    out = Path(out_dir)
    # a process killed during the run (SIGKILL, out of memory) must not leave the files of
    # an earlier run looking like this one's: say "running" first, and drop the old result
    write_manifest(out / "run.json", {"format": MANIFEST_FORMAT, "status": "running",
                                      "completed": False, "partial": True,
                                      "command": None if command is None else list(command),
                                      "files": {}})
    (out / "result.csv").unlink(missing_ok=True)
    result = simulate(system, observers=observers, progress=progress)
    write_csv(out / "result.csv", result.data)
    write_manifest(out / "run.json", manifest(result, command=command,
                                              files={"result": "result.csv"}))
    return result
