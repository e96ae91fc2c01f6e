"""Child processes the tests start exit cleanly, every time.

``tests/trace_support.py`` runs each reference case in a child process.  With a
pythonfmu FMU that has no exit-time fix of its own (the trace player), pythonfmu
0.7.0's exit-time use-after-free aborted the child ("corrupted double-linked list") in
9 of 12 runs of ControllerOpenLoop; the master now resets the wrapper state of every
pythonfmu FMU it loads from atexit (cosim/master/slaves.py).  valgrind sees the invalid
access deterministically; the repeated runs show the abort is gone in practice.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from cosim.traces.crosscheck import case_paths, read_case
from cosim.traces.generators import CASE_NAMES, PLAYER_MODEL, case_definition, case_system_data

from trace_support import build_player

pytestmark = [pytest.mark.fmu, pytest.mark.slow]

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"
TRACE_SUPPORT = Path(__file__).resolve().parent / "trace_support.py"
REPEATS = 20


@pytest.fixture(scope="module")
def case_configs(built_fmus, tmp_path_factory):
    """Case name -> the JSON configuration trace_support's child reads."""
    work = tmp_path_factory.mktemp("stability")
    configs = {}
    for name in CASE_NAMES:
        fmus = dict(built_fmus)
        inputs = case_paths(REFERENCE_DIR, name)["in"]
        if inputs.exists():
            fmus[PLAYER_MODEL] = build_player(inputs, work, tag=name)
        data = case_system_data(read_case(REFERENCE_DIR, name).provenance.settings, fmus)
        if case_definition(name).kind == "closed-loop":
            # what is tested is the child's start and exit with these FMUs, not the 20 s run
            # (checked against the reference elsewhere): 1 s keeps 20 repeats near a minute
            data["experiment"]["stop_time"] = min(data["experiment"]["stop_time"], 1.0)
        path = work / f"{name}.json"
        path.write_text(json.dumps(data), encoding="utf-8")
        configs[name] = path
    return configs


def _run_child(config: Path, index: int) -> tuple[int, str]:
    result = config.with_name(f"{config.stem}_{index}.csv")
    child = subprocess.run([sys.executable, str(TRACE_SUPPORT), str(config), str(result)],
                           capture_output=True, text=True, timeout=600)
    result.unlink(missing_ok=True)
    return child.returncode, child.stderr[-2000:]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_trace_support_children_exit_cleanly_20_times(name, case_configs):
    with ThreadPoolExecutor(max_workers=2) as pool:
        outcomes = list(pool.map(lambda index: _run_child(case_configs[name], index), range(REPEATS)))
    failures = [(index, code, err) for index, (code, err) in enumerate(outcomes) if code != 0]
    assert not failures, f"{len(failures)} of {REPEATS} runs failed; first: exit {failures[0][1]}:\n{failures[0][2]}"
    assert not any("corrupted" in err or "double free" in err for _, err in outcomes)


def test_a_player_child_touches_no_freed_memory_at_exit(case_configs, tmp_path):
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        if os.environ.get("CI"):
            pytest.fail("valgrind is needed for this test in CI")
        pytest.skip("valgrind not installed")
    config = case_configs["ControllerOpenLoop"]
    child = subprocess.run([valgrind, "--undef-value-errors=no", sys.executable, str(TRACE_SUPPORT),
                            str(config), str(tmp_path / "result.csv")],
                           capture_output=True, text=True, timeout=900,
                           env={**os.environ, "PYTHONMALLOC": "malloc"})
    assert child.returncode == 0, child.stderr[-3000:]
    instances = json.loads(config.read_text(encoding="utf-8"))["instances"].values()
    assert any("Player" in entry.get("fmu", "") for entry in instances), "no player FMU in the run"
    # without the master's reset this names finalizePythonInterpreter (measured)
    assert "finalizePythonInterpreter" not in child.stderr, child.stderr[-3000:]
