"""Nothing is left behind: extraction folders (commands, pool workers, killed processes) and
memory per instantiate/free cycle.

Where the remaining per-cycle growth comes from (pythonfmu 0.7.0's C wrapper, not this
project): docs/loading-and-limits.md, "Memory per instantiate/free cycle".
"""
from __future__ import annotations

import gc
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import tracemalloc
from pathlib import Path

import pytest

from cosim.master import archive
from cosim.master.execution import Execution
from cosim.master.loading import system_from_dict

pytestmark = pytest.mark.fmu


def paper_like(fmus: dict, *, stop_time: float = 0.01) -> dict:
    return {"experiment": {"stop_time": stop_time, "step_size": 0.005},
            "instances": {"plant": {"fmu": str(fmus["PendulumPlant"])},
                          "controller": {"fmu": str(fmus["RNFCController"])}},
            "connections": [{"from": "plant.q1", "to": "controller.q1"},
                            {"from": "controller.u1", "to": "plant.u1"}]}


def extraction_folders(directory: Path) -> list[str]:
    return sorted(path.name for path in directory.glob("cosim-fmus-*"))


# ------------------------------------------------------------------------- folders

def test_a_run_leaves_no_extraction_folder(built_fmus, tmp_path):
    import json

    temp = tmp_path / "tmp"
    temp.mkdir()
    config = tmp_path / "system.toml"
    data = paper_like(built_fmus)
    config.write_text(textwrap.dedent(f'''\
        [experiment]
        stop_time = 0.01
        step_size = 0.005
        [instances.plant]
        fmu = {json.dumps(data["instances"]["plant"]["fmu"])}
        [instances.controller]
        fmu = {json.dumps(data["instances"]["controller"]["fmu"])}
    '''))
    env = {**os.environ, "TMPDIR": str(temp)}
    child = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(config), "--out", str(tmp_path / "out")],
                           env=env, capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr
    assert (tmp_path / "out" / "result.csv").is_file()
    assert extraction_folders(temp) == []


def test_pool_workers_leave_no_extraction_folder(built_fmus, tmp_path, monkeypatch):
    from cosim.experiments.runner import Case, run_cases

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))  # the spawned workers read it
    system = system_from_dict(paper_like(built_fmus), source="leaks")
    cases = [Case(name=f"rho_{rho}", label=f"rho {rho}", group="rho",
                  parameters=(("controller.rho", rho),)) for rho in (0.04, 0.08, 0.2)]
    runs = run_cases(system, cases, jobs=2, progress=False)
    assert all(run.completed for run in runs), [run.error for run in runs]
    assert extraction_folders(temp) == []


def test_folders_of_killed_processes_are_removed_later(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"cosim-fmus-{dead.pid}-abc"
    young = tmp_path / f"cosim-fmus-{dead.pid}-young"
    alive = tmp_path / f"cosim-fmus-{os.getppid()}-alive"
    other = tmp_path / "cosim-fmus-notapid"
    for folder in (stale, young, alive, other):
        (folder / "0-Model" / "resources").mkdir(parents=True)
    old = time.time() - 2 * archive.STALE_EXTRACTION_AGE
    for folder in (stale, alive, other):
        os.utime(folder, (old, old))
    removed = archive.remove_stale_extractions(tmp_path)
    assert removed == [stale]
    assert not stale.exists() and young.exists() and alive.exists() and other.exists()


# ------------------------------------------------------------------------- memory per cycle

def _cycle(system) -> None:
    with Execution(system) as execution:
        execution.initialize()
        execution.step()


def test_instantiate_free_cycles_leave_no_class_behind(built_fmus):
    """pythonfmu 0.7.0 keeps every class its findClass sees: the slave module defines none."""
    system = system_from_dict(paper_like(built_fmus), source="leaks")
    _cycle(system)
    gc.collect()

    def classes():
        return [obj for obj in gc.get_objects()
                if isinstance(obj, type) and obj.__name__ in ("PendulumPlant", "RNFCController")]

    before = len(classes())
    for _ in range(30):
        _cycle(system)
    gc.collect()
    assert len(classes()) == before, "a class object per instantiate is kept alive"


def test_instantiate_free_python_allocations_per_cycle(built_fmus):
    """Python-level growth per cycle of both FMUs: 9.6 kB before (a new slave class per
    instantiate), about 3.6 kB now, 2.2 kB of it what pythonfmu's C wrapper compiles and
    keeps (measured)."""
    system = system_from_dict(paper_like(built_fmus), source="leaks")
    for _ in range(20):
        _cycle(system)
    gc.collect()
    tracemalloc.start()
    try:
        start = tracemalloc.take_snapshot()
        cycles = 100
        for _ in range(cycles):
            _cycle(system)
        gc.collect()
        end = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    growth = sum(stat.size_diff for stat in end.compare_to(start, "filename")) / cycles
    assert growth < 5500, f"{growth:.0f} bytes per instantiate/free cycle"


@pytest.mark.slow
def test_rss_over_2000_instantiate_free_cycles(built_fmus):
    """RSS per cycle of both FMUs: 10.8 KiB before, about 5.2 KiB now (measured)."""
    system = system_from_dict(paper_like(built_fmus), source="leaks")

    def rss_kib():
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1024

    for _ in range(50):
        _cycle(system)
    gc.collect()
    start = rss_kib()
    for _ in range(2000):
        _cycle(system)
    gc.collect()
    per_cycle = (rss_kib() - start) / 2000
    assert per_cycle < 7.5, f"RSS grew {per_cycle:.2f} KiB per instantiate/free cycle"


def _extract_then_wait(fmu: str) -> str:
    """Pool task: extract an FMU, then wait to be terminated."""
    directory = archive.extracted_fmu(Path(fmu), None, max_extracted_bytes=archive.DEFAULT_MAX_EXTRACTED_BYTES)
    Path(directory, "..", "..", "extracted.flag").resolve().write_text(directory)
    time.sleep(300)
    return directory


def test_terminated_pool_workers_leave_no_extraction_folder(built_fmus, tmp_path, monkeypatch):
    """Ctrl-C or an error makes the pool terminate() its workers (SIGTERM); they clean up first."""
    import multiprocessing

    from cosim.experiments.runner import _worker_started

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setenv("TMPDIR", str(temp))
    pool = multiprocessing.get_context("spawn").Pool(1, initializer=_worker_started)
    try:
        pool.apply_async(_extract_then_wait, (str(built_fmus["PendulumPlant"]),))
        deadline = time.time() + 120
        while not (temp / "extracted.flag").exists() and time.time() < deadline:
            time.sleep(0.1)
        assert extraction_folders(temp), "the worker did not extract the FMU"
    finally:
        pool.terminate()
        pool.join()
    assert extraction_folders(temp) == []
