"""FMI semantics of a run: an FMU that ends the simulation early, and multi-rate recording.

* Early end: an FMU whose fmi2DoStep returns fmi2Discard and which then reports
  ``fmi2GetBooleanStatus(fmi2Terminated) = true`` ends the run as completed early (exit 0),
  with the last step in the results, as fmpy's simulate_fmu does.  The FMU is a Stair built
  in C by the test (tests/c_fmus.py), since no package ships the Reference-FMUs' binaries.
* Multi-rate: between its communication points a slower instance's columns hold what it
  reported at the last one.
"""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

import cosim
from cosim.cli import main as cli_main
from cosim.master.loading import system_from_dict
from cosim.master.results import read_csv

from c_fmus import build_stair
from master_fixtures import build_fmu

pytestmark = pytest.mark.fmu


@pytest.fixture(scope="module")
def stair(tmp_path_factory):
    return build_stair(tmp_path_factory.mktemp("stair"))


def stair_config(tmp_path, stair, *, stop_time=10.0):
    path = tmp_path / "stair.toml"
    path.write_text(textwrap.dedent(f'''
        [experiment]
        stop_time = {stop_time}
        step_size = 0.2
        [instances.stair]
        fmu = "{stair.as_posix()}"
    '''))
    return path


def test_discard_then_terminated_ends_the_run_as_completed_early(stair, tmp_path, capsys):
    out = tmp_path / "out"
    status = cli_main(["run", str(stair_config(tmp_path, stair)), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 0, err
    assert "instance 'stair', t = 9 s: the FMU ended the simulation" in err
    assert err.startswith("rnfc-cosim run: completed early: instance")
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["completed"] is True and run["partial"] is False
    assert run["error"] is None
    assert run["stopped_early"] == {
        "instance": "stair", "time": 9.0,
        "reason": "the FMU ended the simulation (fmi2DoStep returned discard, then "
                  "fmi2GetBooleanStatus(fmi2Terminated) = true)"}
    assert run["steps"] == 45 and run["planned_steps"] == 50 and run["last_time"] == 9.0
    data = read_csv(out / "result.csv")
    # the results include the last step: the counter reached 10 at t = 9 s
    assert data["time"][-1] == 9.0 and data["stair.counter"][-1] == 10
    assert len(data) == 46 and data["stair.counter"][-2] == 9


def test_the_early_end_matches_fmpy(stair):
    import fmpy

    reference = fmpy.simulate_fmu(str(stair), stop_time=10.0, output_interval=0.2)
    system = system_from_dict({"experiment": {"stop_time": 10.0, "step_size": 0.2},
                               "instances": {"stair": {"fmu": str(stair)}}}, source="test")
    result = cosim.simulate(system)
    assert result.completed and result.error is None
    assert result.stopped_early.instance == "stair" and result.stopped_early.time == 9.0
    np.testing.assert_allclose(result["time"], reference["time"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(result["stair.counter"], reference["counter"])


def test_a_run_that_ends_before_the_fmu_stops_is_an_ordinary_run(stair, tmp_path):
    result = cosim.run_to_directory(cosim.load_system(stair_config(tmp_path, stair, stop_time=5.0)),
                                    tmp_path / "out")
    assert result.completed and result.stopped_early is None and result.last_time == 5.0
    assert json.loads((tmp_path / "out" / "run.json").read_text())["stopped_early"] is None


@pytest.fixture(scope="module")
def loop_fmus(tmp_path_factory):
    directory = tmp_path_factory.mktemp("semantics_fmus")
    return {"lag": build_fmu("Lag", directory / "lag", module_name="cosim_semantics_lag"),
            "gain": build_fmu("Gain", directory / "gain", module_name="cosim_semantics_gain")}


def loop(fmus, *, gain_multiple, output_interval=None, algorithm="jacobi"):
    experiment = {"stop_time": 0.48, "step_size": 0.01, "algorithm": algorithm}
    if output_interval is not None:
        experiment["output_interval"] = output_interval
    return system_from_dict({
        "experiment": experiment,
        "instances": {"lag": {"fmu": str(fmus["lag"]), "parameters": {"a": 2.0, "x0": 1.0}},
                      "gain": {"fmu": str(fmus["gain"]), "parameters": {"k": -3.0},
                               "step_multiple": gain_multiple}},
        "connections": [{"from": "lag.x", "to": "gain.u"}, {"from": "gain.y", "to": "lag.u"}],
    }, source="test")


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel"])
def test_a_slow_instance_records_the_values_it_holds(loop_fmus, algorithm):
    result = cosim.simulate(loop(loop_fmus, gain_multiple=2, algorithm=algorithm))
    steps = result["gain.steps"]
    # step_multiple = 2: rows 2j and 2j+1 both show the gain as at t = 2j h (j steps taken),
    # not, on the odd rows, its state at the end of the macro step still running (t + h)
    np.testing.assert_array_equal(steps, np.arange(49) // 2)
    np.testing.assert_array_equal(result["gain.y"][1::2], result["gain.y"][0:-1:2])
    # the fast instance is read at every base step
    assert np.all(np.diff(result["lag.x"]) != 0)


def test_held_values_do_not_depend_on_the_output_interval(loop_fmus):
    """Output points that are not the slow instance's communication points (every 3rd base
    step against every 4th) show the values it reported at its last one."""
    every_step = cosim.simulate(loop(loop_fmus, gain_multiple=4))
    every_third = cosim.simulate(loop(loop_fmus, gain_multiple=4, output_interval=0.03))
    np.testing.assert_allclose(every_third["time"], every_step["time"][::3], rtol=0, atol=1e-15)
    for column in ("lag.x", "gain.y", "gain.steps"):
        np.testing.assert_array_equal(every_third[column], every_step[column][::3])
    np.testing.assert_array_equal(every_third["gain.steps"], (3 * np.arange(17)) // 4)


def test_a_refused_step_of_our_fmus_stays_a_failure(built_fmus):
    """pythonfmu's C wrapper reports fmi2Terminated = true after every discard; our plant's
    refused step (the pendulum diverged) must still fail the run, not end it early."""
    from cosim.master.errors import FMICallError
    from master_fixtures import paper_system

    # h = 2 ms exceeds the stability limit of rho = 0.04 (about 1 ms): the plant refuses a step
    result = cosim.simulate(paper_system(built_fmus).replace(step_size=0.002, output_interval=0.002,
                                                             stop_time=1.0))
    assert not result.completed and result.stopped_early is None
    assert isinstance(result.error, FMICallError) and result.error.status == "discard"
    assert result.error.instance == "plant" and "diverged" in str(result.error)


def test_per_step_calls_keep_the_gil_only_for_fmus_of_pythonfmu(stair, loop_fmus, tmp_path):
    # a pythonfmu FMU runs in this interpreter and takes the GIL at once: its calls keep it;
    # a C FMU's calls release it, so that other threads run while it steps
    import ctypes

    from cosim.master.execution import Execution

    pythonapi = ctypes._FUNCFLAG_PYTHONAPI
    for system, name, keeps in ((cosim.load_system(stair_config(tmp_path, stair)), "stair", False),
                                (loop(loop_fmus, gain_multiple=1), "lag", True)):
        with Execution(system) as execution:
            slave = execution.slaves[name]
            step = slave._direct("fmi2DoStep", ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                                 ctypes.c_int)
            assert bool(type(step)._flags_ & pythonapi) is keeps, name
            execution.initialize()
            execution.run()
            assert execution.finished
