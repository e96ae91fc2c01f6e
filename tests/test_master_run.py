"""The master on FMUs that are not ours (pythonfmu Lag and Gain built in the test).

Expected traces come from a few lines below that apply the agreed co-simulation
semantics (docs/fmu-variables.md, "Semantics") to the Lag's exact update; the master must reproduce them
for Jacobi, Gauss-Seidel and a multi-rate set-up.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import cosim
from cosim.cli import main as cli_main
from cosim.master.errors import ConfigError, FMICallError
from cosim.master.observers import Observer
from cosim.master.results import read_csv
from cosim.master.loading import system_from_dict

from master_fixtures import build_fmu, import_slave, lag_step
from child_signals import default_signals

pytestmark = pytest.mark.fmu

A, X0, K_GAIN, H = 2.0, 1.0, -3.0, 0.01


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    directory = tmp_path_factory.mktemp("generic_fmus")
    return {
        "lag": build_fmu("Lag", directory / "lag", module_name="cosim_runtest_lag"),
        "gain": build_fmu("Gain", directory / "gain", module_name="cosim_runtest_gain"),
        "fixed_lag": build_fmu("Lag", directory / "fixed", module_name="cosim_runtest_fixedlag",
                               variable_step=False),
    }


def loop_system(fmus, *, algorithm="jacobi", order=None, lag_multiple=1, gain_multiple=1,
                stop_time=0.5, lag_fmu="lag", lag_parameters=None, output_interval=None):
    experiment = {"stop_time": stop_time, "step_size": H, "algorithm": algorithm}
    if order is not None:
        experiment["order"] = order
    if output_interval is not None:
        experiment["output_interval"] = output_interval
    return system_from_dict({
        "experiment": experiment,
        "instances": {
            "lag": {"fmu": str(fmus[lag_fmu]), "step_multiple": lag_multiple,
                    "parameters": {"a": A, "x0": X0, **(lag_parameters or {})}},
            "gain": {"fmu": str(fmus["gain"]), "step_multiple": gain_multiple,
                     "parameters": {"k": K_GAIN}},
        },
        "connections": [{"from": "lag.x", "to": "gain.u"}, {"from": "gain.y", "to": "lag.u"}],
    }, source="test")


def expected_loop(*, algorithm, order=("lag", "gain"), lag_multiple=1, gain_multiple=1, steps):
    """lag.x and gain.y after each base step under the agreed semantics (time t0 + k h)."""
    x = X0
    gain_u = X0                 # initialisation: gain.u <- lag.x, lag.u <- gain.y
    lag_u = K_GAIN * gain_u
    x_buffer, y_buffer = x, K_GAIN * gain_u
    xs, ys = [x], [K_GAIN * gain_u]
    for k in range(steps):
        if algorithm == "jacobi":
            if k % lag_multiple == 0:
                lag_u = y_buffer
            if k % gain_multiple == 0:
                gain_u = x_buffer
            if k % lag_multiple == 0:
                x = lag_step(x, lag_u, A, lag_multiple * H)
            if (k + 1) % lag_multiple == 0:
                x_buffer = x
            if (k + 1) % gain_multiple == 0:
                y_buffer = K_GAIN * gain_u
        else:
            # each publishes at its place in the order in the base step that ends its macro step
            for name in order:
                if name == "gain":
                    if k % gain_multiple == 0:
                        gain_u = x_buffer
                    if (k + 1) % gain_multiple == 0:
                        y_buffer = K_GAIN * gain_u
                if name == "lag":
                    if k % lag_multiple == 0:
                        lag_u = y_buffer
                        x = lag_step(x, lag_u, A, lag_multiple * H)
                    if (k + 1) % lag_multiple == 0:
                        x_buffer = x
        xs.append(x)
        ys.append(K_GAIN * gain_u)
    return np.array(xs), np.array(ys)


@pytest.mark.parametrize("algorithm, order", [("jacobi", None), ("gauss-seidel", ["lag", "gain"]),
                                              ("gauss-seidel", ["gain", "lag"])])
def test_generic_fmus_follow_the_semantics(fmus, algorithm, order):
    result = cosim.simulate(loop_system(fmus, algorithm=algorithm, order=order))
    assert result.completed and result.error is None and result.steps == 50
    np.testing.assert_allclose(result["time"], 0.0 + np.arange(51) * H, rtol=0, atol=0)
    xs, ys = expected_loop(algorithm=algorithm, order=order or ("lag", "gain"), steps=50)
    np.testing.assert_allclose(result["lag.x"], xs, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(result["gain.y"], ys, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(result["gain.steps"], np.arange(51))


def test_jacobi_and_gauss_seidel_differ(fmus):
    jacobi = cosim.simulate(loop_system(fmus, algorithm="jacobi"))
    seidel = cosim.simulate(loop_system(fmus, algorithm="gauss-seidel", order=["gain", "lag"]))
    assert np.max(np.abs(jacobi["lag.x"] - seidel["lag.x"])) > 1e-3


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel"])
def test_multi_rate(fmus, algorithm):
    system = loop_system(fmus, algorithm=algorithm, order=["gain", "lag"], gain_multiple=4, stop_time=0.48)
    result = cosim.simulate(system)
    assert result.completed and result.steps == 48
    xs, ys = expected_loop(algorithm=algorithm, order=("gain", "lag"), gain_multiple=4, steps=48)
    np.testing.assert_allclose(result["lag.x"], xs, rtol=1e-13, atol=1e-15)
    # between its communication points (every 4th base step) the gain's row holds what it
    # reported at the last one, not its value at the end of the macro step still running
    held = 4 * (np.arange(49) // 4)
    np.testing.assert_allclose(result["gain.y"], ys[held], rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(result["gain.steps"], np.arange(49) // 4)


def test_in_process_slave_matches_the_fmu(fmus, tmp_path):
    lag_class = import_slave("Lag", tmp_path, module_name="cosim_runtest_lag_inproc")
    gain_class = import_slave("Gain", tmp_path, module_name="cosim_runtest_gain_inproc")
    from cosim.master.description import InstanceSpec
    from cosim.master.model_info import model_info_from_slave_class
    import dataclasses

    system = loop_system(fmus, algorithm="gauss-seidel", order=["gain", "lag"])
    instances = tuple(dataclasses.replace(spec, fmu=None, slave_class=cls,
                                          model=model_info_from_slave_class(cls))
                      for spec, cls in zip(system.instances, (lag_class, gain_class)))
    in_process = cosim.simulate(system.replace(instances=instances))
    via_fmu = cosim.simulate(system)
    assert isinstance(instances[0], InstanceSpec)
    for name in ("lag.x", "gain.y", "gain.steps"):
        np.testing.assert_array_equal(in_process[name], via_fmu[name])


def test_output_interval_and_shortened_last_step(fmus):
    system = loop_system(fmus, stop_time=0.105, output_interval=0.03)
    result = cosim.simulate(system)
    assert result.completed and result.steps == 11
    # samples at t0, every 3 steps, and at the (shortened) end
    np.testing.assert_allclose(result["time"], [0.0, 0.03, 0.06, 0.09, 0.105], rtol=0, atol=1e-15)
    xs, _ = expected_loop(algorithm="jacobi", steps=10)
    # the final step has size 0.005: apply it to the expected value after 10 steps
    y_buffer_after_10 = K_GAIN * expected_loop(algorithm="jacobi", steps=9)[0][-1]
    x_end = lag_step(xs[-1], y_buffer_after_10, A, 0.105 - (0.0 + 10 * H))
    assert result["lag.x"][-1] == pytest.approx(x_end, rel=1e-13)


def test_fixed_step_fmu_refuses_a_shortened_step(fmus, tmp_path, capsys):
    with pytest.raises(ConfigError, match="canHandleVariableCommunicationStepSize=false"):
        loop_system(fmus, lag_fmu="fixed_lag", stop_time=0.105)
    assert loop_system(fmus, lag_fmu="fixed_lag", stop_time=0.1).base_step_count == 10


def write_toml(tmp_path, fmus, *, extra_lag="", stop_time=0.5, step_size=H):
    text = textwrap.dedent(f'''
        [experiment]
        stop_time = {stop_time}
        step_size = {step_size}
        algorithm = "gauss-seidel"

        [instances.lag]
        fmu = "{fmus["lag"].as_posix()}"
        [instances.lag.parameters]
        a = {A}
        x0 = {X0}
        {extra_lag}

        [instances.gain]
        fmu = "{fmus["gain"].as_posix()}"
        [instances.gain.parameters]
        k = {K_GAIN}

        [[connections]]
        from = "lag.x"
        to = "gain.u"
        [[connections]]
        from = "gain.y"
        to = "lag.u"
    ''')
    path = tmp_path / "loop.toml"
    path.write_text(text)
    return path


def test_cli_run_writes_results_and_manifest(fmus, tmp_path, capsys):
    config = write_toml(tmp_path, fmus)
    out = tmp_path / "out"
    status = cli_main(["run", str(config), "--set", "gain.k=-1.5", "--stop-time", "0.2",
                       "--algorithm", "jacobi", "--out", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert captured.err == ""  # quiet when stderr is not a terminal
    data = read_csv(out / "result.csv")
    assert data.dtype.names == ("time", "lag.x", "gain.y", "gain.steps")
    assert len(data) == 21 and data["time"][-1] == pytest.approx(0.2)
    assert data["gain.y"][0] == pytest.approx(-1.5 * X0)
    run = json.loads((out / "run.json").read_text())
    assert run["completed"] is True and run["partial"] is False and run["steps"] == 20
    assert run["configuration"]["experiment"]["algorithm"] == "jacobi"
    assert run["configuration"]["instances"]["gain"]["parameters"]["k"] == -1.5
    import hashlib

    lag_entry = next(f for f in run["fmus"] if f["instance"] == "lag")
    assert lag_entry["sha256"] == hashlib.sha256(fmus["lag"].read_bytes()).hexdigest()
    assert lag_entry["guid"] and run["tools"]["fmpy"] and run["platform"]["system"]
    assert run["wall_time_s"] > 0
    assert not list(out.glob(".*.tmp"))  # atomic writes left no temporary files


@pytest.mark.parametrize("mode, status_name", [(0, "fatal"), (1, "discard")])
def test_fmu_failure_mid_run(fmus, tmp_path, capsys, mode, status_name):
    config = write_toml(tmp_path, fmus, extra_lag=f"fail_at = 0.2\nfail_mode = {mode}")
    out = tmp_path / "out"
    status = cli_main(["run", str(config), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1
    assert "instance 'lag'" in err and "t = 0.2 s" in err
    assert f"fmi2DoStep returned {status_name}" in err
    assert "lag gave up at t = 0.2 s on purpose" in err  # the FMU's own logged message
    run = json.loads((out / "run.json").read_text())
    assert run["completed"] is False and run["partial"] is True
    assert run["error"]["instance"] == "lag" and run["error"]["time"] == pytest.approx(0.2)
    data = read_csv(out / "result.csv")
    # samples up to the last good step: t = 0 .. 0.2 (the step from 0.2 failed)
    np.testing.assert_allclose(data["time"], np.arange(21) * H, atol=1e-15)


def test_a_fatal_foreign_pythonfmu_fmu_is_left_allocated_and_the_process_goes_on(fmus, caplog):
    """Lag is a plain pythonfmu FMU: after fmi2Fatal pythonfmu 0.7.0 has already released its
    Python objects, so the master must not free it (that would corrupt the heap); the other
    instance is freed, and the same FMUs run again in this process."""
    import gc

    system = loop_system(fmus, lag_parameters={"fail_at": 0.05})
    with caplog.at_level("WARNING"):
        result = cosim.simulate(system)
    assert not result.completed and isinstance(result.error, FMICallError)
    assert result.error.status == "fatal" and result.steps == 5
    assert "not calling fmi2FreeInstance after fmi2Fatal" in caplog.text
    gc.collect()
    again = cosim.simulate(loop_system(fmus))
    assert again.completed


class InterruptAt(Observer):
    def __init__(self, time_s):
        self.time_s = time_s
        self.finished_called = False

    def sampled(self, step, time, values):
        if time >= self.time_s:
            raise KeyboardInterrupt

    def finished(self, *, steps, completed, error):
        self.finished_called = True


def test_keyboard_interrupt_gives_partial_results(fmus, tmp_path):
    observer = InterruptAt(0.1)
    result = cosim.run_to_directory(loop_system(fmus), tmp_path / "out", observers=[observer])
    assert result.interrupted and not result.completed and observer.finished_called
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["partial"] is True and run["interrupted"] is True
    assert "interrupted" in run["error"]["message"]
    assert len(read_csv(tmp_path / "out" / "result.csv")) == 11  # t = 0 .. 0.1

def test_ctrl_c_on_the_command_line(fmus, tmp_path):
    config = write_toml(tmp_path, fmus, stop_time=200.0, step_size=1e-4)  # far too long to finish
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(config), "--out", str(out)],
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                               preexec_fn=default_signals)
    # signal once the run streams rows, not after a fixed sleep: on a loaded machine the
    # child's start-up alone took over 3 s, and a Ctrl-C before the run is another case
    deadline = time.monotonic() + 60.0
    partial = out / "result.csv.partial"
    while not (partial.exists() and partial.read_bytes().count(b"\n") > 1):
        assert process.poll() is None and time.monotonic() < deadline, "the run did not start streaming"
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 1, err
    run = json.loads((out / "run.json").read_text())
    assert run["partial"] is True and run["completed"] is False and run["steps"] > 0
    # the interrupt is the master's, taken between steps: not an FMU failure
    assert run["interrupted"] is True, run["error"]
    assert "interrupted" in err and "fatal" not in err, err
    assert len(read_csv(out / "result.csv")) >= 1


_CTRL_C_WHILE_EXITING = """
import atexit, os, signal, sys, threading, time
from cosim.master import interrupts


def ctrl_c_while_exiting():   # runs after the master's clean-up, before the entry point's last handler
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.3)


interrupts.hold_until_exit()  # what main() does first: its atexit handler runs last
atexit.register(ctrl_c_while_exiting)
config, out, first_after = sys.argv[1], sys.argv[2], float(sys.argv[3])
sys.argv = ["rnfc-cosim", "run", config, "--out", out]
if first_after > 0:   # a first Ctrl-C that interrupts the run
    threading.Timer(first_after, os.kill, (os.getpid(), signal.SIGINT)).start()
from cosim._entry import main
sys.exit(main())
"""


@pytest.mark.parametrize("stop_time, first_after, status", [(200.0, 2.0, 1), (0.05, 0.0, 0)],
                         ids=["interrupted", "completed"])
def test_a_ctrl_c_while_the_command_exits_is_ignored(fmus, tmp_path, stop_time, first_after, status):
    """A Ctrl-C during the atexit clean-up (after a first one stopped the run, or after a run that
    completed) neither ends the process by the signal nor prints a traceback from atexit."""
    config = write_toml(tmp_path, fmus, stop_time=stop_time, step_size=1e-4)
    out = tmp_path / "out"
    child = subprocess.run([sys.executable, "-c", _CTRL_C_WHILE_EXITING, str(config), str(out),
                            str(first_after)], capture_output=True, text=True, timeout=120,
                           cwd=tmp_path, preexec_fn=default_signals)
    assert child.returncode == status, child.stderr
    assert "Traceback" not in child.stderr and "Exception ignored" not in child.stderr, child.stderr
    assert "SIGINT: the process is exiting; ignored" in child.stderr
    assert json.loads((out / "run.json").read_text())["status"] == (
        "interrupted" if status else "completed")


def test_two_ctrl_c_in_a_row_on_the_command_line(fmus, tmp_path):
    """The second Ctrl-C, 20 ms after the first, may come while the run writes its files or while
    the process exits: either way the run ends as interrupted, exit 1, without a traceback."""
    config = write_toml(tmp_path, fmus, stop_time=200.0, step_size=1e-4)
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(config), "--out", str(out)],
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                               preexec_fn=default_signals)
    time.sleep(3.0)
    process.send_signal(signal.SIGINT)
    time.sleep(0.02)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 1, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"


_SIGNALS_WHILE_FINALIZING = """
import atexit, os, subprocess, sys
from cosim.master import interrupts
interrupts.hold_until_exit()              # as the command line's entry point does, first
import numpy, fmpy                        # modules for the interpreter to tear down
interrupts.defer_until_exit()             # as it does once the command has ended
# runs first of the atexit handlers: a child sends SIGINT every millisecond, 500 times at most (an
# exited process stays a zombie, which kill still reaches, until the test reaps it)
atexit.register(lambda: subprocess.Popen(
    ["/bin/sh", "-c", f"for i in $(seq 500); do kill -INT {os.getpid()} || exit 0; sleep 0.001; done"],
    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
print("exiting", flush=True)
"""


def test_signals_in_the_last_milliseconds_of_the_exit_are_ignored(tmp_path):
    """After the atexit handlers the interpreter resets every Python signal handler to the default
    action, so a Ctrl-C there ended the command by the signal (exit -2; a CI run of
    test_two_ctrl_c_in_a_row_on_the_command_line hit it). The last atexit handler ignores them."""
    child = subprocess.run([sys.executable, "-c", _SIGNALS_WHILE_FINALIZING], capture_output=True, text=True,
                           timeout=60, cwd=tmp_path, preexec_fn=default_signals)
    assert child.returncode == 0, (child.returncode, child.stderr[-2000:])
    assert child.stdout.strip() == "exiting"


_INTERRUPT_THEN_RUN_AGAIN = """
import gc, json, os, signal, sys, threading
import cosim
system = cosim.load_system(sys.argv[1], fmu_paths={"plant": sys.argv[2], "controller": sys.argv[3]})
threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT)).start()
first = cosim.simulate(system)              # 20 s of the paper's loop: interrupted after 1 s
gc.collect()
second = cosim.simulate(system.replace(stop_time=0.05))
gc.collect()
print(json.dumps({"first_interrupted": first.interrupted, "first_completed": first.completed,
                  "first_error": str(first.error), "second_completed": second.completed}))
"""


def test_ctrl_c_in_a_script_leaves_our_fmus_usable(built_fmus, tmp_path):
    """Interrupt the paper's loop from a script, collect garbage, run again: no crash, no fatal."""
    config = Path(__file__).resolve().parents[1] / "experiments" / "paper.toml"
    child = subprocess.run([sys.executable, "-c", _INTERRUPT_THEN_RUN_AGAIN, str(config),
                            str(built_fmus["PendulumPlant"]), str(built_fmus["RNFCController"])],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path,
                           preexec_fn=default_signals)
    assert child.returncode == 0, child.stderr
    report = json.loads(child.stdout.strip().splitlines()[-1])
    assert report["first_interrupted"] is True and report["first_completed"] is False, report
    assert "fatal" not in report["first_error"], report
    assert report["second_completed"] is True, report


def test_export_ssp_round_trip(fmus, tmp_path, capsys):
    from fmpy.ssp.ssd import read_ssd

    config = write_toml(tmp_path, fmus)
    package = tmp_path / "loop.ssp"
    assert cli_main(["export-ssp", str(config), str(package), "--set", "lag.a=5"]) == 0
    ssd = read_ssd(str(package), validate=True)  # fmpy's reader checks the SSP 1.0 schema
    components = {c.name: c for c in ssd.system.elements}
    assert set(components) == {"lag", "gain"}
    assert components["lag"].source == "resources/Lag.fmu"
    kinds = {c.name: c.kind for c in components["lag"].connectors}
    assert kinds["u"] == "input" and kinds["x"] == "output" and kinds["a"] == "parameter"
    values = {p.name: (p.type, float(p.value)) for p in
              components["lag"].parameterBindings[0].parameterValues[0].parameters}
    assert values == {"a": ("Real", 5.0), "x0": ("Real", X0)}
    gain_values = components["gain"].parameterBindings[0].parameterValues[0].parameters
    assert [(p.name, float(p.value)) for p in gain_values] == [("k", K_GAIN)]
    connections = {(c.startElement, c.startConnector, c.endElement, c.endConnector)
                   for c in ssd.system.connections}
    assert connections == {("lag", "x", "gain", "u"), ("gain", "y", "lag", "u")}
    import zipfile

    with zipfile.ZipFile(package) as archive:
        assert archive.read("resources/Gain.fmu") == fmus["gain"].read_bytes()


class FilesDuringTheRun(Observer):
    """Looks at the output folder while the run steps."""

    def __init__(self, out):
        self.out = out
        self.seen = None

    def sampled(self, step, time, values):
        if step > 0 and self.seen is None:
            self.seen = (json.loads((self.out / "run.json").read_text()),
                         (self.out / "result.csv").exists())


def test_run_to_directory_never_leaves_an_old_result_looking_current(fmus, tmp_path):
    out = tmp_path / "out"
    cosim.run_to_directory(loop_system(fmus), out)
    assert json.loads((out / "run.json").read_text())["status"] == "completed"
    watcher = FilesDuringTheRun(out)
    cosim.run_to_directory(loop_system(fmus), out, observers=(watcher,))
    during, result_exists = watcher.seen
    assert during["status"] == "running" and during["completed"] is False
    assert not result_exists  # the earlier run's result.csv is gone while this one runs
    after = json.loads((out / "run.json").read_text())
    assert after["status"] == "completed" and (out / "result.csv").exists()
