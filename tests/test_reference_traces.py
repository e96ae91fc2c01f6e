"""The checked-in reference traces (tests/reference) and the FMUs validated against them.

What these checks are: the traces are regression pins made by fmu_src, the code the FMUs
bundle.  Validating an FMU against a same-discretisation trace is a consistency check of
the FMI wrapping and the master; only the two ``...Exact`` plant cases (solve_ivp, another
integrator on the same equations) check the FMU's integration.  The independent check of
the equations themselves is tests/test_oracle.py.

* the files follow the cross-check layout, stay within 1 MB, carry provenance, and
  are what ``rnfc-cosim reference`` regenerates (every case, to 1e-12);
* the closed-loop cases are set up as experiments/paper.toml;
* every case re-simulated with freshly built FMUs through the master passes its
  validation (same discretisation: rtol 1e-6, atol 1e-9; plant against solve_ivp:
  1e-6 absolute), and a plant with m1 + 1 % fails it.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from cosim import cli
from cosim.traces.crosscheck import MAX_FILE_BYTES, case_paths, read_case, validate_names
from cosim.traces.generators import (CASE_NAMES, CASES, COMMAND, PAPER_CONTROLLER_PARAMETERS,
                                    PAPER_EXPERIMENT, PAPER_PLANT_PARAMETERS, PLAYER_MODEL,
                                    case_definition, case_system, case_system_data)
from cosim.master.model_info import read_model_info
from cosim.traces.validation import ToleranceMethod, compare_traces

from trace_support import build_player, simulate_isolated

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
REFERENCE_DIR = ROOT / "tests" / "reference"
PAPER_TOML = ROOT / "experiments" / "paper.toml"


def _method(validation: dict) -> ToleranceMethod:
    assert validation["method"] == "tolerance"
    return ToleranceMethod(rtol=validation["rtol"], atol=validation["atol"])


# ------------------------------------------------------------------------------ the files

@pytest.mark.parametrize("name", CASE_NAMES)
def test_case_files_follow_the_layout(name):
    case = read_case(REFERENCE_DIR, name)  # raises on any broken CSV/.opt rule
    paths = case_paths(REFERENCE_DIR, name)
    sidecar = json.loads(paths["json"].read_text(encoding="utf-8"))
    for file_name, entry in sidecar["files"].items():
        path = REFERENCE_DIR / file_name
        assert path.stat().st_size <= MAX_FILE_BYTES, file_name
        # the sidecar's hashes tie the provenance to these very files
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"], file_name
        if "stride" in entry:
            assert entry["stride"] == 1, f"{file_name} was decimated by the writer"
    provenance = case.provenance
    assert provenance.command == COMMAND
    assert provenance.version and provenance.date
    settings = provenance.settings
    assert settings["kind"] == case_definition(name).kind
    has_player = any(entry["model"] == PLAYER_MODEL for entry in settings["system"]["instances"].values())
    assert (case.inputs is not None) == has_player
    # the experiment in .opt is the co-simulation's
    experiment = settings["system"]["experiment"]
    assert case.options.start_time == experiment["start_time"]
    assert case.options.stop_time == experiment["stop_time"]
    assert case.options.step_size == experiment["step_size"]
    # recorded on the co-simulation's output grid
    expected = experiment["start_time"] + experiment["output_interval"] * np.arange(case.reference.n_samples)
    np.testing.assert_allclose(case.reference.time, expected, rtol=0, atol=1e-12)
    if case.inputs is not None:
        # inputs at every communication point, written exactly as t0 + k h
        steps = experiment["start_time"] + experiment["step_size"] * np.arange(case.inputs.n_samples)
        np.testing.assert_array_equal(case.inputs.time, steps)


def test_no_stray_files_in_the_reference_folder():
    expected = {path.name for name in CASE_NAMES for key, path in case_paths(REFERENCE_DIR, name).items()
                if key != "in" or path.exists()}
    assert {path.name for path in REFERENCE_DIR.iterdir()} == expected


@pytest.mark.parametrize("name", CASE_NAMES)
def test_recorded_system_is_the_generators(name):
    # a cheap drift check for every case: settings["system"] is the set-up the code uses now
    stored = read_case(REFERENCE_DIR, name).provenance.settings["system"]
    assert json.loads(json.dumps(stored)) == json.loads(json.dumps(case_system(name)))


def test_closed_loop_cases_use_the_paper_set_up():
    paper = tomllib.loads(PAPER_TOML.read_text(encoding="utf-8"))
    experiment = paper["experiment"]
    for key, value in PAPER_EXPERIMENT.items():
        assert experiment[key] == value, key
    assert paper["instances"]["plant"]["parameters"] == PAPER_PLANT_PARAMETERS
    assert paper["instances"]["controller"]["parameters"] == PAPER_CONTROLLER_PARAMETERS
    for instance in ("plant", "controller"):
        assert paper["instances"][instance].get("step_multiple", 1) == 1
    rhos = []
    for case in CASES:
        if case.kind != "closed-loop":
            continue
        system = case_system(case.name)
        assert {(c["from"], c["to"]) for c in system["connections"]} == \
            {(c["from"], c["to"]) for c in paper["connections"]}
        interval = system["experiment"]["output_interval"]
        # a multiple of the paper's output interval, so the paper's runs can be validated too
        assert math.isclose(interval / experiment["output_interval"],
                            round(interval / experiment["output_interval"]), rel_tol=1e-9)
        rhos.append(system["instances"]["controller"]["parameters"]["rho"])
    assert rhos == [0.04, 0.08, 0.12]


def _generator_marks(name):
    """The closed loops take some 2.5 s each to regenerate: in the slow set."""
    return [pytest.mark.slow] if case_definition(name).kind == "closed-loop" else []


#: regenerated traces must equal the checked-in ones to 1e-12, relative or absolute (a relative
#: bound alone fails where a value crosses zero). Observed: 0 before the float step paths of
#: issue 12; since then at most 2.5e-13 absolute (u_r2 of the closed loops, which reaches 178).
#: The checked-in files are the older code's: this pin shows the new code keeps its numbers.
REGENERATION_RTOL = 1e-12
REGENERATION_ATOL = 1e-12


@pytest.mark.parametrize("name", [pytest.param(n, marks=_generator_marks(n)) for n in CASE_NAMES])
def test_reference_command_regenerates_the_checked_in_trace(name, tmp_path, capsys):
    """Every generator runs: ``rnfc-cosim reference`` remakes each case, and it equals the file.

    A regression pin, not an independent check: generator and trace both come from fmu_src.
    It catches a changed generator (an input applied one step late, a state read one step
    early) and any change of fmu_src that moves a trace by more than 1e-12.
    """
    status = cli.main(["reference", "--out", str(tmp_path), "--cases", name])
    assert status == 0
    assert name in capsys.readouterr().out
    fresh, stored = read_case(tmp_path, name), read_case(REFERENCE_DIR, name)
    assert fresh.options == stored.options
    method = ToleranceMethod(rtol=REGENERATION_RTOL, atol=REGENERATION_ATOL)
    assert fresh.reference.names == stored.reference.names
    report = compare_traces(fresh.reference, stored.reference, method=method)
    assert report.alignment == "same grid"
    assert report.passed, report.format()
    assert (fresh.inputs is None) == (stored.inputs is None)
    if stored.inputs is not None:
        assert fresh.inputs.names == stored.inputs.names
        report = compare_traces(fresh.inputs, stored.inputs, method=method)
        assert report.alignment == "same grid"
        assert report.passed, report.format()
    fresh_settings = json.loads(json.dumps(dict(fresh.provenance.settings)))
    assert fresh_settings == json.loads(json.dumps(dict(stored.provenance.settings)))


def test_reference_command_refuses_an_unknown_case(tmp_path, capsys):
    assert cli.main(["reference", "--out", str(tmp_path), "--cases", "NoSuchCase"]) == 2
    assert "NoSuchCase" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------------------------ the FMUs

@pytest.fixture(scope="module")
def case_fmus(built_fmus, tmp_path_factory):
    """Model name -> FMU per case: the project's FMUs plus a player of the case's inputs."""
    out = tmp_path_factory.mktemp("players")
    fmus = {}
    for name in CASE_NAMES:
        paths = dict(built_fmus)
        inputs = case_paths(REFERENCE_DIR, name)["in"]
        if inputs.exists():
            paths[PLAYER_MODEL] = build_player(inputs, out, tag=name)
        fmus[name] = paths
    return fmus


@pytest.fixture(scope="module")
def cosim_runs(case_fmus, tmp_path_factory, request):
    """The selected cases re-simulated through the master, two at a time in child processes.

    Returns ``{name: Future of (Trace, wall time)}``; the runs start when the first
    test asks and go on in the background while earlier results are checked.  Only
    cases whose test was selected run (``-m "not slow"`` skips the closed loops).
    """
    selected = {item.callspec.params["name"] for item in request.session.items
                if getattr(item, "originalname", None) == "test_fmus_reproduce_the_reference"}
    work = tmp_path_factory.mktemp("runs")
    pool = ThreadPoolExecutor(max_workers=2)
    # the long closed loops first, so that they overlap the short cases
    order = sorted((n for n in CASE_NAMES if n in selected),
                   key=lambda n: case_definition(n).kind != "closed-loop")
    futures = {}
    for name in order:
        settings = read_case(REFERENCE_DIR, name).provenance.settings
        futures[name] = pool.submit(simulate_isolated, case_system_data(settings, case_fmus[name]),
                                    work, tag=name)
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def _marks(name):
    return [pytest.mark.fmu] + ([pytest.mark.slow] if case_definition(name).kind == "closed-loop" else [])


@pytest.mark.parametrize("name", [pytest.param(n, marks=_marks(n)) for n in CASE_NAMES])
def test_fmus_reproduce_the_reference(name, cosim_runs):
    case = read_case(REFERENCE_DIR, name)
    validation = case.provenance.settings["validation"]
    result, _ = cosim_runs[name].result()
    report = compare_traces(result, case.reference, method=_method(validation),
                            prefix=validation["prefix"])
    assert report.alignment == "same grid"
    assert len(report.variables) == len(case.reference.names)
    assert report.passed, report.format()


@pytest.mark.fmu
@pytest.mark.parametrize("name", CASE_NAMES)
def test_reference_names_are_model_variables(name, case_fmus):
    case = read_case(REFERENCE_DIR, name)
    system = case.provenance.settings["system"]
    models = {model: read_model_info(path) for model, path in case_fmus[name].items()}
    variables = {}
    for instance, entry in system["instances"].items():
        variables[instance] = models[entry["model"]]
    if case.provenance.settings["validation"]["prefix"] is None:
        # system traces: instance.variable, every one an output of that instance
        known = [f"{instance}.{v.name}" for instance, info in variables.items()
                 for v in info.with_causality("output")]
    else:
        info = variables[case.provenance.settings["validation"]["prefix"]]
        known = [v.name for v in info.with_causality("output")]
    assert validate_names(case.reference, known) == []
    if case.inputs is not None:
        under_test = [i for i, e in system["instances"].items() if e["model"] != PLAYER_MODEL][0]
        inputs = [v.name for v in variables[under_test].with_causality("input")]
        assert validate_names(case.inputs, inputs) == []


@pytest.mark.fmu
@pytest.mark.parametrize("name", ["PlantChirp", "PlantChirpExact"])
def test_a_plant_with_m1_one_percent_heavier_fails(name, case_fmus, tmp_path):
    case = read_case(REFERENCE_DIR, name)
    settings = case.provenance.settings
    m1 = settings["system"]["instances"]["plant"]["parameters"]["m1"]
    data = case_system_data(settings, case_fmus[name], parameter_overrides={"plant.m1": 1.01 * m1})
    result, _ = simulate_isolated(data, tmp_path, tag=f"{name}_m1")
    validation = settings["validation"]
    report = compare_traces(result, case.reference, method=_method(validation),
                            prefix=validation["prefix"])
    assert not report.passed
    failed = {v.name for v in report.failed}
    assert {"q1", "dq1"} <= failed
    # not a marginal miss: the deviation is orders of magnitude beyond the tolerance
    worst = max(v.max_deviation for v in report.variables)
    assert worst > 1e3 * max(validation["atol"], 1e-9)
