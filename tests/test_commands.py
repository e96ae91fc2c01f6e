"""The command line's contract, for every command.

* exit status 0 success, 1 simulation/validation failure or Ctrl-C, 2 bad usage,
  configuration or path;
* one line on stderr, never a traceback;
* a bad output path (a file, a read-only folder) is exit 2 before anything is built or run;
* Ctrl-C in ``paper``: exit 1, ``"status": "interrupted"`` in its manifest, finished runs kept;
* the library prints nothing when the caller has not configured logging.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from child_signals import default_signals

ROOT = Path(__file__).resolve().parents[1]
PAPER_TOML = ROOT / "experiments" / "paper.toml"


def _cli(args, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


@pytest.fixture(scope="module")
def readonly_dir(tmp_path_factory) -> Path:
    """A folder nothing can be written into, also for root (who ignores permission bits).

    As a normal user, a folder with mode 0o555; as root, a path under /sys, where even root
    may not create entries.
    """
    if os.geteuid() != 0:
        folder = tmp_path_factory.mktemp("readonly")
        folder.chmod(0o555)
        return folder / "out"
    folder = Path("/sys/rnfc-cosim-readonly-test")
    with pytest.raises(OSError):
        folder.mkdir()
    return folder


@pytest.fixture(scope="module")
def paper_config(built_fmus, tmp_path_factory) -> Path:
    """experiments/paper.toml with the FMU paths of the session's freshly built FMUs."""
    text = PAPER_TOML.read_text(encoding="utf-8")
    text = text.replace('"../build/fmus/PendulumPlant.fmu"', json.dumps(str(built_fmus["PendulumPlant"])))
    text = text.replace('"../build/fmus/RNFCController.fmu"', json.dumps(str(built_fmus["RNFCController"])))
    path = tmp_path_factory.mktemp("config") / "paper.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def traces(tmp_path_factory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("traces")
    (folder / "result.csv").write_text("time,plant.q1\n0,0\n1,2\n", encoding="utf-8")
    (folder / "ref.csv").write_text('"time","q1"\n0,0\n1,1\n', encoding="utf-8")
    return folder / "result.csv", folder / "ref.csv"


def _commands(where: Path, config: Path, fmu_dir: Path, traces) -> dict[str, list]:
    """Each command with `where` as its output path (the parts that need no FMUs are short)."""
    result, reference = traces
    short = ["--stop-time", "0.5", "--settle-time", "0.1"]
    sweep_spec = config.parent / "sweep.toml"
    sweep_spec.write_text(f'[sweep]\nsystem = "{config.name}"\nsettle_time = 0.1\n[experiment]\nstop_time = 0.1\n'
                          '[grid]\n"controller.rho" = [0.04]\n', encoding="utf-8")
    return {
        "build": ["build", "--out", where],
        "run": ["run", config, "--stop-time", "0.01", "--out", where],
        "export-ssp": ["export-ssp", config, where / "paper.ssp" if where.is_dir() else where],
        "validate": ["validate", result, reference, "--plot", where],
        "reference": ["reference", "--cases", "PlantChirp", "--out", where],
        "paper": ["paper", "--out", where, "--fmu-dir", fmu_dir, *short, "--rho", "0.12", "0.04",
                  "--extra-rho", "--no-ablation", "--jobs", "1"],
        "step-study": ["step-study", "--out", where, "--fmu-dir", fmu_dir, "--rho", "0.12", "--steps", "10",
                       *short, "--no-bisect", "--jobs", "1"],
        "sweep": ["sweep", sweep_spec, "--out", where, "--workers", "1"],
    }


COMMANDS = ("build", "run", "export-ssp", "validate", "reference", "paper", "step-study", "sweep")


@pytest.mark.fmu
@pytest.mark.parametrize("command", COMMANDS)
def test_an_output_path_that_is_a_file_is_exit_2_with_one_line(command, tmp_path, paper_config, built_fmus,
                                                               traces):
    a_file = tmp_path / "taken"
    a_file.write_text("not a folder\n")
    fmu_dir = Path(built_fmus["PendulumPlant"]).parent
    args = _commands(a_file, paper_config, fmu_dir, traces)[command]
    if command == "export-ssp":  # its output is a file: a folder in its place is the mistake
        args = ["export-ssp", paper_config, tmp_path]
    done = _cli(args, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    line = _one_line(done.stderr)
    assert line.startswith(f"rnfc-cosim {command}: error: ") and "is a f" in line, line
    assert a_file.read_text() == "not a folder\n"


@pytest.mark.fmu
@pytest.mark.parametrize("command", COMMANDS)
def test_a_read_only_output_folder_is_exit_2_with_one_line(command, tmp_path, readonly_dir, paper_config,
                                                           built_fmus, traces):
    fmu_dir = Path(built_fmus["PendulumPlant"]).parent
    args = _commands(readonly_dir, paper_config, fmu_dir, traces)[command]
    if command == "export-ssp":
        args = ["export-ssp", paper_config, readonly_dir / "paper.ssp"]
    done = _cli(args, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    line = _one_line(done.stderr)
    assert line.startswith(f"rnfc-cosim {command}: error: ") and "cannot write there" in line, line
    assert str(readonly_dir) in line


@pytest.mark.fmu
def test_each_command_says_in_one_line_what_it_wrote(tmp_path, paper_config, built_fmus):
    out = tmp_path / "run"
    done = _cli(["run", paper_config, "--stop-time", "0.01", "--out", out], cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert done.stdout.count("\n") == 1, done.stdout
    assert done.stdout.startswith(f"rnfc-cosim run: wrote {out / 'result.csv'} and {out / 'run.json'} (20 steps"), \
        done.stdout
    assert (out / "result.csv").is_file()
    done = _cli(["export-ssp", paper_config, tmp_path / "paper.ssp"], cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith(f"rnfc-cosim export-ssp: wrote {tmp_path / 'paper.ssp'} (2 components")
    fmu_dir = Path(built_fmus["PendulumPlant"]).parent
    done = _cli(["build", "--out", fmu_dir], cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.strip() == (f"rnfc-cosim build: {fmu_dir / 'PendulumPlant.fmu'} up to date, skipped; "
                                   f"{fmu_dir / 'RNFCController.fmu'} up to date, skipped")


@pytest.mark.fmu
def test_a_failed_run_is_one_line_with_the_time_rounded_to_the_step(tmp_path, paper_config):
    # h = 2 ms is beyond the stability limit at rho = 0.04 (about 1 ms): the plant FMU discards a step
    done = _cli(["run", paper_config, "--step-size", "0.002", "--output-interval", "0.002", "--stop-time", "1",
                 "--out", tmp_path / "failed"], cwd=tmp_path)
    assert done.returncode == 1
    line = _one_line(done.stderr)
    assert line.startswith("rnfc-cosim run: simulation failed: instance 'plant', t = "), line
    assert "fmi2DoStep returned discard" in line and "diverged" in line and "partial results" in line
    assert line.count("diverged") == 1  # the FMU's message once, not again as a log line
    assert "00000" not in line and "99999" not in line, line  # no 0.059999999999999998
    run = json.loads((tmp_path / "failed" / "run.json").read_text())
    assert run["partial"] is True and "[DISCARD]" in json.dumps(run["error"])  # the full log is kept


def test_ctrl_c_and_unexpected_errors_in_any_command_are_one_line(monkeypatch, capsys):
    from cosim import cli
    from cosim.commands import build

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "main", interrupted)
    assert cli.main(["build"]) == 1
    assert capsys.readouterr().err == "rnfc-cosim build: interrupted\n"

    def broken(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(build, "main", broken)
    assert cli.main(["build"]) == 1
    assert capsys.readouterr().err == ("rnfc-cosim build: internal error: ZeroDivisionError: a bug "
                                       "(-vv shows the traceback)\n")
    with pytest.raises(ZeroDivisionError):
        cli.main(["-vv", "build"])


def test_a_missing_config_is_exit_2_before_anything_is_built(tmp_path):
    done = _cli(["paper", "--config", tmp_path / "nope.toml", "--out", tmp_path / "out", "--fmu-dir",
                 tmp_path / "fmus"], cwd=tmp_path)
    assert done.returncode == 2
    line = _one_line(done.stderr)
    assert "nope.toml" in line and "does not exist" in line
    assert not (tmp_path / "fmus").exists() and not (tmp_path / "out").exists()


def test_run_finds_the_shipped_config_by_name_and_says_to_build_first(tmp_path):
    # `run paper.toml` in a folder without it: the shipped paper system, as `sweep robustness.toml`
    # finds the shipped study; without built FMUs, one line that says to build them
    from cosim.experiments.runner import find_paper_config

    done = _cli(["run", "paper.toml", "--stop-time", "0.01"], cwd=tmp_path)
    assert done.returncode == 2
    line = _one_line(done.stderr)
    assert line.startswith(f"rnfc-cosim run: error: {find_paper_config()}: instances.plant.fmu: FMU file "
                           f"'{tmp_path / 'build' / 'fmus' / 'PendulumPlant.fmu'}' does not exist"), line
    assert line.endswith("; run `rnfc-cosim build` first (it builds the project's FMUs into build/fmus)")
    assert not (tmp_path / "results").exists()


@pytest.mark.fmu
def test_run_of_the_shipped_config_runs_the_fmus_built_in_the_current_folder(tmp_path, built_fmus):
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "fmus").symlink_to(Path(built_fmus["PendulumPlant"]).parent)
    done = _cli(["run", "paper", "--stop-time", "0.01"], cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    run = json.loads((tmp_path / "results" / "run-paper" / "run.json").read_text())
    assert run["status"] == "completed"
    assert {fmu["path"] for fmu in run["fmus"]} == {
        str((tmp_path / "build" / "fmus" / name).resolve()) for name in ("PendulumPlant.fmu", "RNFCController.fmu")}


@pytest.mark.fmu
@pytest.mark.parametrize("command", ["paper", "step-study"])
@pytest.mark.parametrize("instance_entry, key, fragment", [
    ("fmu = {foreign}", "instances.plant.fmu", "is the model 'Lag'"),
    ('python = "some_module:SomePlant"', "instances.plant.python", "not the Python class 'some_module:SomePlant'"),
])
def test_a_config_that_names_another_plant_is_refused_not_swapped(tmp_path, paper_config, command,
                                                                  instance_entry, key, fragment):
    """paper and step-study run the FMUs they build; a configuration naming another model as the
    plant was run with ours (exit 0, verdicts on the paper): now exit 2 before anything is built."""
    from master_fixtures import build_fmu

    foreign = build_fmu("Lag", tmp_path / "lag", module_name=f"cosim_cmd_foreign_{command.replace('-', '_')}")
    text = paper_config.read_text(encoding="utf-8").splitlines()
    start = text.index("[instances.plant]")
    fmu_line = next(i for i in range(start, len(text)) if text[i].startswith("fmu ="))
    text[fmu_line] = instance_entry.format(foreign=json.dumps(str(foreign)))
    config = tmp_path / "other.toml"
    config.write_text("\n".join(text) + "\n", encoding="utf-8")
    done = _cli([command, "--config", config, "--out", tmp_path / "out", "--fmu-dir", tmp_path / "fmus"],
                cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    line = _one_line(done.stderr)
    assert f"{config}: {key}: the paper's experiment runs the project's PendulumPlant FMU as 'plant'" in line
    assert fragment in line and f"rnfc-cosim run {config}" in line
    assert not (tmp_path / "fmus").exists() and not (tmp_path / "out").exists()


@pytest.mark.fmu
@pytest.mark.parametrize("signum", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)],
                         ids=["SIGINT", "SIGTERM"])
def test_ctrl_c_in_paper(built_fmus, tmp_path, signum):
    """Like test_master_run.test_ctrl_c_on_the_command_line: SIGINT after the first run came back.

    SIGTERM (``kill PID``, a batch system's time limit) to the parent alone does the same."""
    fmu_dir = Path(built_fmus["PendulumPlant"]).parent
    out = tmp_path / "paper"
    process = subprocess.Popen(
        [sys.executable, "-m", "cosim.cli", "-v", "paper", "--out", str(out), "--fmu-dir", str(fmu_dir),
         "--stop-time", "3", "--settle-time", "1", "--jobs", "1"],  # 9 runs, one at a time
        stderr=subprocess.PIPE, text=True, cwd=tmp_path, preexec_fn=default_signals)
    seen = []
    for line in process.stderr:  # -v: the parent logs each run that comes back
        seen.append(line)
        if ": completed in " in line:
            break
    process.send_signal(signum)
    rest = process.communicate(timeout=120)[1]
    err = "".join(seen) + rest
    assert process.returncode == 1, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("rnfc-cosim paper: interrupted;"), err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["interrupted"] is True
    assert manifest["completed"] is False and manifest["partial"] is True
    statuses = {case["name"]: case["status"] for case in manifest["cases"]}
    assert statuses["rho_0.04"] == "completed", statuses  # the first case had come back
    assert "not run" in statuses.values(), statuses
    finished = [name for name, status in statuses.items() if status != "not run"]
    for name in finished:  # what was finished stays written
        assert (out / "traces" / f"{name}.npz").is_file(), name
        assert manifest["files"][f"trace:{name}"] == f"traces/{name}.npz"
    assert not (out / "summary.md").exists()  # no summary of an interrupted job


_SIMULATE_QUIETLY = """
import logging, sys
import cosim
if sys.argv[4] == "configured":
    logging.basicConfig(level=logging.WARNING)
system = cosim.load_system(sys.argv[1], fmu_paths={"plant": sys.argv[2], "controller": sys.argv[3]})
result = cosim.simulate(system.replace(step_size=0.002, output_interval=None, stop_time=1.0))
assert not result.completed and result.error is not None  # the plant discarded a step
"""


@pytest.mark.fmu
def test_simulate_prints_nothing_when_logging_is_not_configured(built_fmus, tmp_path):
    args = [sys.executable, "-c", _SIMULATE_QUIETLY, str(PAPER_TOML), str(built_fmus["PendulumPlant"]),
            str(built_fmus["RNFCController"])]
    quiet = subprocess.run([*args, "default"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stdout == "" and quiet.stderr == ""
    # the same failure with logging configured by the caller: the FMU's message reaches it
    loud = subprocess.run([*args, "configured"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert loud.returncode == 0, loud.stderr
    assert "[DISCARD]" in loud.stderr and "cosim.fmu.plant" in loud.stderr


_CTRL_C_WHILE_IMPORTING = """
import builtins, sys
real_import = builtins.__import__

def interrupting_import(name, globals=None, locals=None, fromlist=(), level=0):
    # the Ctrl-C lands while the command line's modules are imported
    if name in ("cli", "cosim.cli") or (level and name == "cli"):
        raise KeyboardInterrupt
    return real_import(name, globals, locals, fromlist, level)

builtins.__import__ = interrupting_import
from cosim._entry import main
sys.exit(main())
"""


def test_ctrl_c_while_the_program_starts_is_one_line_and_exit_1(tmp_path):
    """The console script's entry catches a Ctrl-C during the imports (before any command runs)."""
    child = subprocess.run([sys.executable, "-c", _CTRL_C_WHILE_IMPORTING], capture_output=True, text=True,
                           timeout=60, cwd=tmp_path)
    assert child.returncode == 1, child.stderr
    assert child.stderr == "rnfc-cosim: interrupted while starting; nothing was run\n"


def test_the_package_imports_the_master_only_when_used():
    """``import cosim`` stays light, so the entry point is in place before numpy and fmpy load."""
    code = ("import sys, cosim\n"
            "light = 'numpy' not in sys.modules and 'cosim.master' not in sys.modules\n"
            "cosim.simulate, cosim.load_system, cosim.SimulationResult\n"
            "print(light, 'cosim.master' in sys.modules)\n")
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert child.stdout.split() == ["True", "True"]


#: what ``rnfc-cosim run`` never needs: the sweep's and the figures' libraries, the other commands'
#: modules, the FMU build and the project's own unbundled models (the FMUs run their bundled copies:
#: cosim.fmus.build loaded fmu_src.rnfc for the FMU specs, the process pool's modules came with the
#: lookup of shipped configs), and the SSP reader for a TOML run; and scipy.linalg (0.15-0.2 s), whose routines the paper's
#: controller takes from their compiled modules (fmu_src/compiled_linalg.py); and importlib.metadata (30 ms), as the
#: versions in run.json are those of the modules imported (cosim/_version.py for the project)
_HEAVY_FOR_RUN = ("matplotlib", "dask", "distributed", "pandas", "tqdm", "cosim.sweep", "cosim.experiments",
                  "cosim.master.ssp_import",
                  "cosim.experiments.paper", "cosim.experiments.runner", "cosim.traces", "cosim.traces.validation",
                  "cosim.fmus", "cosim.fmus.build", "cosim.fmus.design_file", "fmu_src", "fmu_src.rnfc",
                  "concurrent.futures.process", "scipy.linalg", "importlib.metadata")
#: imported only by the FMU launcher's probe of the host today (fmu_launcher/launcher.c, python_host)
_HEAVY_FROM_THE_LAUNCHER = ("scipy.integrate", "scipy.optimize")

_MODULES_AFTER_RUN = """
import atexit, json, sys
heavy = json.loads(sys.argv.pop(1))
atexit.register(lambda: print(json.dumps(sorted(m for m in heavy if m in sys.modules))))
from cosim._entry import main
sys.exit(main())
"""


def _system_file(built_fmus, tmp_path) -> Path:
    text = PAPER_TOML.read_text()
    text = text.replace('"../build/fmus/PendulumPlant.fmu"', json.dumps(str(built_fmus["PendulumPlant"])))
    text = text.replace('"../build/fmus/RNFCController.fmu"', json.dumps(str(built_fmus["RNFCController"])))
    system = tmp_path / "system.toml"
    system.write_text(text)
    return system


def _modules_after_run(built_fmus, tmp_path, heavy) -> list[str]:
    system = _system_file(built_fmus, tmp_path)
    child = subprocess.run([sys.executable, "-c", _MODULES_AFTER_RUN, json.dumps(heavy), "run", str(system),
                            "--stop-time", "0.01", "--out", str(tmp_path / "out")],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert child.returncode == 0, child.stderr
    return json.loads(child.stdout.splitlines()[-1])


@pytest.mark.fmu
def test_run_imports_no_heavy_module(built_fmus, tmp_path):
    """``rnfc-cosim run`` (a whole 0.01 s run) loads neither the sweep's nor the figures' libraries,
    nor the other commands' modules: the command line imports only the command it runs."""
    assert _modules_after_run(built_fmus, tmp_path, list(_HEAVY_FOR_RUN)) == []


def test_the_plant_models_import_scipy_integrate_only_for_the_exact_integrator():
    """fmu_src.pendulum and fmu_src.plant_stepper (and the FMUs' copies) load scipy.integrate lazily."""
    code = ("import sys\n"
            "import fmu_src.pendulum, fmu_src.plant_stepper, fmu_src.arm, fmu_src.vessel\n"
            "print('scipy.integrate' in sys.modules)\n")
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                           check=True, cwd=ROOT)
    assert child.stdout.split() == ["False"]


@pytest.mark.fmu
def test_run_imports_no_exact_integrator(built_fmus, tmp_path):
    """Not even scipy.integrate, which only the plant's adaptive integrator needs (the FMU
    launcher's Python-host probe imported it: fmu_launcher/launcher.c, python_host)."""
    assert _modules_after_run(built_fmus, tmp_path, list(_HEAVY_FROM_THE_LAUNCHER)) == []


@pytest.mark.fmu
def test_run_reads_the_fmus_modules_from_their_shipped_bytecode(built_fmus, tmp_path):
    """The FMUs are extracted afresh in every process; their bundled modules (the models, the
    adapter, the bundled pythonfmu) load from the checked-hash bytecode the build ships
    (cosim.fmus.build._bytecode), not compiled from source at every run.  Without bytecode
    writes, so that only shipped files can be found (``python -v`` says which it read)."""
    system = _system_file(built_fmus, tmp_path)
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    child = subprocess.run([sys.executable, "-v", "-c", "import sys; from cosim._entry import main; sys.exit(main())",
                            "run", str(system), "--stop-time", "0.01", "--out", str(tmp_path / "out")],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert child.returncode == 0, child.stderr[-2000:]
    loaded = [line for line in child.stderr.splitlines() if line.startswith("# code object from ")]
    bundled = [line for line in loaded if "/resources/" in line and "cosim-fmus-" in line]
    from_source = [line for line in bundled if not line.rstrip("'").endswith(".pyc")]
    from_bytecode = [line for line in bundled if line.rstrip("'").endswith(".pyc")]
    # the slave modules (resources/<module>.py: pythonfmu compiles them itself) are the only sources
    assert all(line.rstrip("'").split("/")[-2] == "resources" for line in from_source), from_source
    names = {line.rstrip("'").split("/")[-1].split(".")[0] for line in from_bytecode}
    assert {"rnfc", "rnfc_controller", "pendulum", "pendulum_plant", "slave_core", "fmi_base"} <= names, names


def test_the_command_line_runs_openblas_on_one_thread_unless_told_otherwise():
    """cosim._entry sets OPENBLAS_NUM_THREADS=1 before numpy loads (its pool spun for nothing at
    start-up), and keeps a value the user set."""
    code = ("import atexit, os, sys\n"
            "atexit.register(lambda: print(os.environ.get('OPENBLAS_NUM_THREADS')))\n"
            "from cosim._entry import main\n"
            "sys.exit(main())\n")
    for preset, expected in ((None, "1"), ("2", "2")):
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
        if preset is not None:
            env["OPENBLAS_NUM_THREADS"] = preset
        child = subprocess.run([sys.executable, "-c", code, "--version"], capture_output=True, text=True,
                               timeout=60, cwd=ROOT, env=env)
        assert child.returncode == 0, child.stderr
        assert child.stdout.split()[-1] == expected, (preset, child.stdout)
