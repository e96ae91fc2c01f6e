"""The life cycle of a run's output folder: streamed results, the lock, the checks, signals.

What is asserted here is documented in docs/running.md: result.csv is streamed as
result.csv.partial (flushed at least once a second, renamed at the end, its sha256 in
run.json); a killed or crashed run leaves its samples up to the last flush readable and
run.json saying it did not complete; the folder is checked before anything is loaded;
one run per folder (advisory lock); SIGINT, SIGTERM and SIGHUP stop a run after the
current step and are deferred from start-up to the last byte written.
"""
from __future__ import annotations

import hashlib
import json
import os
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
from cosim.master import results as results_module
from cosim.master.errors import ConfigError, FMICallError
from cosim.master.loading import system_from_dict
from cosim.master.observers import Observer, TimeSeriesRecorder
from cosim.master import output_folder
from cosim.master.output_folder import LOCK_NAME, OutputLock
from cosim.master.results import read_csv

from master_fixtures import build_fmu
from child_signals import default_signals

pytestmark = pytest.mark.fmu

H = 0.01

SELF_INTERRUPT_SOURCE = textwrap.dedent('''
    import os
    import signal
    import time
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real


    class SelfInterrupt(Fmi2Slave):
        """y = 1; sends the process SIGINT while it is being instantiated (when asked to)."""

        author = "rnfc-cosim tests"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.y = 1.0
            self.register_variable(Real("y", causality=Fmi2Causality.output))
            if os.environ.get("COSIM_TEST_SIGINT_ON_INIT") == "1":  # not during the build
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)  # Python runs the handler here, inside the FMU's code

        def do_step(self, current_time, step_size):
            return True
''')


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from pythonfmu.builder import FmuBuilder

    directory = tmp_path_factory.mktemp("lifecycle_fmus")
    source = directory / "src" / "cosim_lifecycle_selfint.py"
    source.parent.mkdir(parents=True)
    source.write_text(SELF_INTERRUPT_SOURCE)
    return {
        "lag": build_fmu("Lag", directory / "lag", module_name="cosim_lifecycle_lag"),
        "gain": build_fmu("Gain", directory / "gain", module_name="cosim_lifecycle_gain"),
        "self_interrupt": Path(FmuBuilder.build_FMU(source, dest=directory / "selfint")),
    }


def loop(fmus, *, stop_time=0.5, step_size=H, gain_multiple=1, output_interval=None, algorithm="jacobi"):
    experiment = {"stop_time": stop_time, "step_size": step_size, "algorithm": algorithm}
    if output_interval is not None:
        experiment["output_interval"] = output_interval
    return {
        "experiment": experiment,
        "instances": {
            "lag": {"fmu": str(fmus["lag"]), "parameters": {"a": 2.0, "x0": 1.0}},
            "gain": {"fmu": str(fmus["gain"]), "parameters": {"k": -3.0}, "step_multiple": gain_multiple},
        },
        "connections": [{"from": "lag.x", "to": "gain.u"}, {"from": "gain.y", "to": "lag.u"}],
    }


def loop_system(fmus, **options):
    return system_from_dict(loop(fmus, **options), source="test")


def write_config(tmp_path, fmus, **options) -> Path:
    """The loop as a TOML file (written by hand: the values are plain)."""
    data = loop(fmus, **options)
    lines = ["[experiment]"]
    lines += [f"{key} = {json.dumps(value)}" for key, value in data["experiment"].items()]
    for name, spec in data["instances"].items():
        lines += [f"[instances.{name}]", f"fmu = {json.dumps(spec['fmu'])}",
                  f"step_multiple = {spec.get('step_multiple', 1)}", f"[instances.{name}.parameters]"]
        lines += [f"{key} = {value!r}" for key, value in spec["parameters"].items()]
    for connection in data["connections"]:
        lines += ["[[connections]]", f'from = "{connection["from"]}"', f'to = "{connection["to"]}"']
    path = tmp_path / "loop.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def start_run(config, out, *extra, env=None):
    return subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(config), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=config.parent, preexec_fn=default_signals,
                            env=None if env is None else {**os.environ, **env})


def wait_for_rows(path: Path, rows: int, timeout: float = 60.0) -> None:
    """Wait until `path` holds at least `rows` complete data rows."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_bytes().count(b"\n") > rows:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {rows} rows in {timeout} s")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- streaming -----------------------------------------------------------------------------

class WatchFolder(Observer):
    """Looks at the output folder while the run steps."""

    def __init__(self, out):
        self.out = out
        self.seen = None

    def sampled(self, step, time, values):
        if step == 10:
            self.seen = {"files": sorted(p.name for p in self.out.iterdir()),
                         "run": json.loads((self.out / "run.json").read_text()),
                         "lock": json.loads((self.out / LOCK_NAME).read_text())}


def test_results_are_streamed_to_a_partial_file_and_renamed_with_their_sha256(fmus, tmp_path):
    out = tmp_path / "out"
    watcher = WatchFolder(out)
    result = cosim.run_to_directory(loop_system(fmus), out, observers=[watcher])
    assert result.completed and result.recorded is None  # nothing held in memory
    during = watcher.seen
    assert "result.csv.partial" in during["files"] and "result.csv" not in during["files"]
    assert during["run"]["status"] == "running" and during["run"]["pid"] == os.getpid()
    assert during["run"]["files"]["result"]["path"] == "result.csv.partial"
    assert during["lock"]["pid"] == os.getpid()
    assert sorted(p.name for p in out.iterdir()) == sorted([LOCK_NAME, "result.csv", "run.json"])
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["samples"] == 51 and run["last_time"] == pytest.approx(0.5)
    assert run["files"]["result"] == {"path": "result.csv", "sha256": sha256(out / "result.csv"),
                                      "bytes": (out / "result.csv").stat().st_size}
    # the streamed file is the text the in-memory result would give, byte for byte
    in_memory = cosim.simulate(loop_system(fmus))
    results_module.write_csv(tmp_path / "memory.csv", in_memory.data)
    assert (tmp_path / "memory.csv").read_bytes() == (out / "result.csv").read_bytes()
    np.testing.assert_array_equal(result.data["lag.x"], in_memory.data["lag.x"])  # read back lazily
    assert (out / LOCK_NAME).read_text() == ""  # released


class SlowSamples(Observer):
    """Sleeps after each sample; at the last one, reads what the partial file holds."""

    def __init__(self, out, *, samples, pause):
        self.partial = out / "result.csv.partial"
        self.samples, self.pause = samples, pause
        self.stamps = []
        self.on_disk = None

    def sampled(self, step, time_s, values):
        self.stamps.append(time.monotonic())
        if len(self.stamps) == self.samples:
            self.on_disk = (time.monotonic(), len(read_csv(self.partial)))
        time.sleep(self.pause)


def test_the_partial_file_is_flushed_at_least_every_second(fmus, tmp_path):
    out = tmp_path / "out"
    slow = SlowSamples(out, samples=16, pause=0.1)
    cosim.run_to_directory(loop_system(fmus, stop_time=0.2), out, observers=[slow])
    now, rows = slow.on_disk
    older = sum(1 for stamp in slow.stamps if stamp < now - 1.2)  # 0.2 s of slack for a busy machine
    assert older >= 3 and rows >= older, (rows, older)


def test_read_csv_leaves_out_a_row_cut_short(tmp_path):
    path = tmp_path / "result.csv.partial"
    path.write_bytes(b"time,a\n0,1\n0.5,2\n1,3")  # killed in the middle of the last row
    data = read_csv(path)
    np.testing.assert_array_equal(data["time"], [0.0, 0.5])
    np.testing.assert_array_equal(data["a"], [1.0, 2.0])
    path.write_bytes(b"time,a\n0,")  # killed in the first row
    assert read_csv(path).dtype.names == ("time", "a") and len(read_csv(path)) == 0
    path.write_bytes(b"time,a\n")  # interrupted before the first sample
    assert len(read_csv(path)) == 0


def test_an_interrupt_before_a_command_defers_it_is_one_line_and_status_1(monkeypatch, capsys):
    from cosim.commands import run as run_command

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_command, "main", interrupted)
    assert cli_main(["run", "any.toml"]) == 1
    assert capsys.readouterr().err == "rnfc-cosim run: interrupted\n"


def test_the_recorder_does_not_allocate_what_a_long_run_plans():
    recorder = TimeSeriesRecorder()
    recorder.started(columns=("a", "b", "c"), sample_count=10**10, system=None)  # 1e6 s at 0.1 ms
    assert recorder.capacity == TimeSeriesRecorder.INITIAL_ROWS
    for k in range(TimeSeriesRecorder.INITIAL_ROWS + 5):
        recorder.sampled(k, float(k), np.array([k, 2.0 * k, 3.0 * k]))
    assert recorder.capacity == 2 * TimeSeriesRecorder.INITIAL_ROWS
    np.testing.assert_array_equal(recorder.data["b"], 2.0 * np.arange(TimeSeriesRecorder.INITIAL_ROWS + 5))


class StopAfter(Observer):
    def __init__(self, samples):
        self.samples = samples
        self.count = 0

    def sampled(self, step, time, values):
        self.count += 1
        if self.count == self.samples:
            raise KeyboardInterrupt


def test_a_1e6_s_run_allocates_nothing_ahead(fmus, tmp_path, monkeypatch):
    import tracemalloc

    system = loop_system(fmus, stop_time=1e6)  # 1e8 samples planned: 3.2 GB as arrays
    monkeypatch.setattr(output_folder.shutil, "disk_usage", lambda path: _Usage(free=1 << 50))
    tracemalloc.start()
    try:
        result = cosim.run_to_directory(system, tmp_path / "out", observers=[StopAfter(3)])
        memory = cosim.simulate(system, observers=[StopAfter(3)])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result.interrupted and result.sample_count == 3 and memory.sample_count == 3
    assert peak < 20e6, peak


_PEAK_RSS = """
import resource, subprocess, sys
child = subprocess.run([sys.executable, "-m", "cosim.cli", *sys.argv[1:]], stdout=subprocess.DEVNULL)
print(child.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
"""


def test_memory_of_run_does_not_grow_with_the_run_length(fmus, tmp_path):
    peaks = {}
    for stop_time in (1.0, 100.0):  # 1,000 and 100,000 rows recorded every step
        config = write_config(tmp_path, fmus, stop_time=stop_time, step_size=1e-3)
        child = subprocess.run([sys.executable, "-c", _PEAK_RSS, "run", str(config),
                                "--out", str(tmp_path / f"out{stop_time:g}")],
                               capture_output=True, text=True, timeout=300, cwd=tmp_path)
        status, peak_kib = child.stdout.split()
        assert status == "0", child.stderr
        peaks[stop_time] = int(peak_kib) * 1024
    assert len(read_csv(tmp_path / "out100" / "result.csv")) == 100_001
    # held in memory, 100,000 rows of 4 values cost 3.2 MB as floats and ~9 MB as CSV text, 3 times over
    assert peaks[100.0] - peaks[1.0] < 6e6, peaks


# -- killed and crashed runs -----------------------------------------------------------------

def _assert_readable_partial(out, *, step_size, min_rows):
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "running" and run["completed"] is False and run["partial"] is True
    assert not (out / "result.csv").exists()
    data = read_csv(out / "result.csv.partial")
    assert len(data) >= min_rows
    np.testing.assert_allclose(data["time"], np.arange(len(data)) * step_size, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(data["lag.x"]))
    return run


def test_sigkill_leaves_the_samples_up_to_the_last_flush(fmus, tmp_path):
    config = write_config(tmp_path, fmus, stop_time=1000.0, step_size=1e-3)
    out = tmp_path / "out"
    process = start_run(config, out)
    wait_for_rows(out / "result.csv.partial", 100)
    time.sleep(1.5)
    process.kill()
    process.communicate(timeout=30)
    assert process.returncode == -signal.SIGKILL
    run = _assert_readable_partial(out, step_size=1e-3, min_rows=100)
    assert run["pid"] == process.pid  # the process that said "running" is gone
    # the kernel dropped the dead run's lock: a new run goes ahead
    assert cli_main(["run", str(config), "--out", str(out), "--stop-time", "0.01"]) == 0


_CRASH_MID_RUN = """
import ctypes, sys, time
import cosim
from cosim.master.observers import Observer

class Crash(Observer):
    def __init__(self):
        self.start = None
    def sampled(self, step, t, values):
        self.start = self.start or time.monotonic()
        if time.monotonic() - self.start > 2.0:
            ctypes.string_at(0)          # a segmentation fault, as a crashing FMU gives

system = cosim.load_system(sys.argv[1])
cosim.run_to_directory(system, sys.argv[2], observers=[Crash()])
"""


def test_a_crash_leaves_the_samples_up_to_the_last_flush(fmus, tmp_path):
    config = write_config(tmp_path, fmus, stop_time=1000.0, step_size=1e-3)
    out = tmp_path / "out"
    child = subprocess.run([sys.executable, "-c", _CRASH_MID_RUN, str(config), str(out)],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert child.returncode == -signal.SIGSEGV, child.stderr
    _assert_readable_partial(out, step_size=1e-3, min_rows=100)


def test_a_write_failure_mid_run_fails_the_run_and_keeps_the_partial_name(fmus, tmp_path, monkeypatch,
                                                                         capsys):
    real_write = results_module.ResultStream._write
    calls = {"n": 0}

    def disk_fills_up(self, payload):
        calls["n"] += 1
        if calls["n"] > 2:  # the header and one chunk fit
            raise OSError(28, "No space left on device")
        return real_write(self, payload)

    monkeypatch.setattr(results_module.ResultStream, "_write", disk_fills_up)
    monkeypatch.setattr(results_module.ResultStream.__init__, "__kwdefaults__",
                        {"flush_interval": 1.0, "chunk_rows": 8})
    out = tmp_path / "out"
    status = cli_main(["run", str(write_config(tmp_path, fmus)), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1
    assert "cannot write result.csv.partial: [Errno 28] No space left on device" in err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and run["files"]["result"]["path"] == "result.csv.partial"
    assert not (out / "result.csv").exists()
    assert len(read_csv(out / "result.csv.partial")) == 8


# -- the checks before stepping ----------------------------------------------------------------

class _Usage:
    def __init__(self, *, free):
        self.total, self.used, self.free = free, 0, free


def _assert_refused(capsys, status, *fragments):
    err = capsys.readouterr().err
    assert status == 2, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err


def test_an_output_path_that_is_a_file_is_refused(fmus, tmp_path, capsys):
    config = write_config(tmp_path, fmus)
    (tmp_path / "taken").write_text("x")
    # the command line checks --out first (cosim/commands/_options.py)
    status = cli_main(["run", str(config), "--out", str(tmp_path / "taken")])
    _assert_refused(capsys, status, f"--out {tmp_path / 'taken'}: is a file, not a folder")
    status = cli_main(["run", str(config), "--out", "/dev/null"])
    _assert_refused(capsys, status, "--out /dev/null: is a file, not a folder")
    status = cli_main(["run", str(config), "--out", "/proc/cosim-test-out"])
    _assert_refused(capsys, status, "--out /proc/cosim-test-out: cannot write there")
    # and run_to_directory checks the folder itself, for callers of the API
    system = loop_system(fmus)
    with pytest.raises(ConfigError, match="taken: is not a folder; the output folder must be a directory"):
        cosim.run_to_directory(system, tmp_path / "taken")
    with pytest.raises(ConfigError, match="^/dev/null: is not a folder"):
        cosim.run_to_directory(system, "/dev/null")
    with pytest.raises(ConfigError, match="below: cannot create the output folder .*must be a writable directory"):
        cosim.run_to_directory(system, tmp_path / "taken" / "below")
    with pytest.raises(ConfigError, match="^/proc/cosim-test-out: cannot create the output folder"):
        cosim.run_to_directory(system, "/proc/cosim-test-out")


def test_a_folder_that_is_not_writable_is_refused_before_anything_runs(fmus, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    real_access = os.access
    monkeypatch.setattr(output_folder.os, "access",
                        lambda path, mode: False if Path(path) == out else real_access(path, mode))
    status = cli_main(["run", str(write_config(tmp_path, fmus)), "--out", str(out)])
    _assert_refused(capsys, status, f"{out}: the output folder is not writable")
    assert list(out.iterdir()) == []  # nothing was written, nothing run


def test_a_folder_without_room_for_the_planned_result_is_refused(fmus, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(output_folder.shutil, "disk_usage", lambda path: _Usage(free=3_000_000))
    out = tmp_path / "out"
    status = cli_main(["run", str(write_config(tmp_path, fmus)), "--out", str(out), "--stop-time", "1000"])
    # 100,001 rows x 4 columns x 25 bytes = 10.0 MB, plus 1 MB for run.json
    _assert_refused(capsys, status, f"{out}: the planned result needs up to 11.0 MB (100001 rows x 4 columns",
                    "but 3.0 MB are free; the output folder must have room for the planned result")
    assert not out.exists()  # refused: the folder the command made is removed again
    # a short run fits
    assert cli_main(["run", str(write_config(tmp_path, fmus)), "--out", str(out)]) == 0


# -- the lock --------------------------------------------------------------------------------

def test_a_second_run_into_a_locked_folder_is_refused_naming_the_holder(fmus, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    config = write_config(tmp_path, fmus)
    with OutputLock(out, command=["rnfc-cosim", "run", "other.toml"]):
        status = cli_main(["run", str(config), "--out", str(out)])
        _assert_refused(capsys, status, f"{out}: another run is writing to this output folder "
                        f"(pid {os.getpid()}, since ", ": rnfc-cosim run other.toml)",
                        "one run per output folder at a time (advisory lock on .cosim.lock)")
        with pytest.raises(ConfigError, match=f"pid {os.getpid()}"):
            cosim.run_to_directory(loop_system(fmus), out)
    assert not (out / "run.json").exists()
    assert cli_main(["run", str(config), "--out", str(out)]) == 0


def test_two_processes_one_folder(fmus, tmp_path):
    config = write_config(tmp_path, fmus, stop_time=1000.0, step_size=1e-3)
    out = tmp_path / "out"
    first = start_run(config, out)
    try:
        wait_for_rows(out / "result.csv.partial", 10)
        second = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(config), "--out", str(out)],
                                capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert second.returncode == 2, second.stderr
        assert f"another run is writing to this output folder (pid {first.pid}" in second.stderr
        assert json.loads((out / "run.json").read_text())["pid"] == first.pid  # left alone
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert first.returncode == 1


# -- signals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("signal_number", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
def test_signals_stop_the_run_after_a_step(fmus, tmp_path, signal_number):
    config = write_config(tmp_path, fmus, stop_time=1000.0, step_size=1e-3)
    out = tmp_path / "out"
    process = start_run(config, out)
    wait_for_rows(out / "result.csv.partial", 10)
    process.send_signal(signal_number)
    _, err = process.communicate(timeout=60)
    name = signal.Signals(signal_number).name
    assert process.returncode == 1, err
    assert "rnfc-cosim run: interrupted: t = " in err and f"interrupted by {name}" in err, err
    assert "Traceback" not in err and "fatal" not in err, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and run["interrupted"] is True and run["completed"] is False
    assert f"interrupted by {name}" in run["error"]["message"]
    assert run["files"]["result"]["sha256"] == sha256(out / "result.csv")
    assert not (out / "result.csv.partial").exists()
    assert len(read_csv(out / "result.csv")) == run["samples"] >= 10


def test_a_burst_of_ctrl_c_loses_nothing(fmus, tmp_path):
    config = write_config(tmp_path, fmus, stop_time=1000.0, step_size=1e-3)
    out = tmp_path / "out"
    process = start_run(config, out)
    wait_for_rows(out / "result.csv.partial", 10)
    for _ in range(20):  # some arrive while the run stops and while it writes its files
        if json.loads((out / "run.json").read_text())["status"] != "running":
            break  # the files are final: what comes now is no longer deferred
        process.send_signal(signal.SIGINT)
        time.sleep(0.002)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 1, err
    assert "already stopping" in err and "Traceback" not in err, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted"
    assert run["files"]["result"]["sha256"] == sha256(out / "result.csv")


def test_ctrl_c_while_the_results_are_written_is_deferred(fmus, tmp_path, monkeypatch):
    """A Ctrl-C that lands in the final writes (closing the stream, run.json) changes nothing."""
    real_close, real_manifest = results_module.ResultStream.close, results_module.write_manifest
    from cosim.master import api

    def close_interrupted(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here
        return real_close(self)

    def manifest_interrupted(path, content):
        if content["status"] != "running":  # the final run.json
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        return real_manifest(path, content)

    monkeypatch.setattr(results_module.ResultStream, "close", close_interrupted)
    monkeypatch.setattr(api, "write_manifest", manifest_interrupted)
    out = tmp_path / "out"
    result = cosim.run_to_directory(loop_system(fmus), out)
    # every step was taken before the interrupt: the run completed, and its files are whole
    assert result.completed and not result.interrupted
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "completed" and run["samples"] == 51
    assert run["files"]["result"]["sha256"] == sha256(out / "result.csv")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


def test_ctrl_c_during_instantiation_is_an_interruption_not_an_fmu_failure(fmus, tmp_path):
    config = tmp_path / "selfint.toml"
    config.write_text(textwrap.dedent(f'''
        [experiment]
        stop_time = 1.0
        step_size = 0.1
        [instances.s]
        fmu = "{fmus["self_interrupt"].as_posix()}"
    '''))
    out = tmp_path / "out"
    process = start_run(config, out, env={"COSIM_TEST_SIGINT_ON_INIT": "1"})
    _, err = process.communicate(timeout=120)
    assert process.returncode == 1, err
    assert "interrupted by SIGINT" in err and "no samples: the run stopped before the first one" in err, err
    assert "fmi2Instantiate" not in err and "fatal" not in err and "Traceback" not in err, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and run["samples"] == 0 and run["error"]["type"] == "SimulationError"
    assert read_csv(out / "result.csv").dtype.names == ("time", "s.y")


def test_ctrl_c_while_loading_is_deferred_to_an_interrupted_run(fmus, tmp_path, capsys, monkeypatch):
    real_load = cosim.load_system

    def load_interrupted(path, **options):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here, during start-up
        return real_load(path, **options)

    monkeypatch.setattr(cosim, "load_system", load_interrupted)
    out = tmp_path / "out"
    status = cli_main(["run", str(write_config(tmp_path, fmus)), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1 and "interrupted by SIGINT" in err and "Traceback" not in err, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and run["steps"] == 0


def test_an_fmu_failure_is_still_a_failure_not_an_interruption(fmus, tmp_path):
    system = loop_system(fmus)
    system = system.with_parameters({"lag.fail_at": 0.1})
    result = cosim.run_to_directory(system, tmp_path / "out")
    assert not result.completed and not result.interrupted and isinstance(result.error, FMICallError)
    assert json.loads((tmp_path / "out" / "run.json").read_text())["status"] == "failed"
