"""The SSP export as other tools read it: units, the experiment, one parameter set, ecos's run.

ecos (through ecospy, in this process) loads the exported package by itself: it reads the
structure, the connections and the parameter values from the SSD, not from us. Its run
is compared with our master's Jacobi run of the same description, since ecos exchanges
Jacobi-style.
"""
from __future__ import annotations

import math
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest

import cosim
from cosim.master.ssp import ANNOTATION_TYPE, PARAMETER_SET, export_ssp
from cosim.master.units import BASE_UNITS, parse_unit
from tests.master_fixtures import paper_system
from tests.test_fmu_tools import _import_ecospy

SSD = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
SSC = "{http://ssp-standard.org/SSP1/SystemStructureCommon}"
SSV = "{http://ssp-standard.org/SSP1/SystemStructureParameterValues}"
STATES = ("q1", "dq1", "q2", "dq2")


@pytest.mark.parametrize("name, expected", [
    ("rad", {"rad": 1}),
    ("rad/s2", {"rad": 1, "s": -2}),
    ("N", {"kg": 1, "m": 1, "s": -2}),
    ("J", {"kg": 1, "m": 2, "s": -2}),
    ("m/s2", {"m": 1, "s": -2}),
    ("1/s2", {"s": -2}),
    ("rad2.s", {"rad": 2, "s": 1}),
    ("rad/(N.s2)", {"kg": -1, "m": -1, "rad": 1}),
    ("1", {}),
    ("kN.m", {"kg": 1, "m": 2, "s": -2}),
])
def test_unit_names_give_their_si_exponents(name, expected):
    unit = parse_unit(name)
    assert unit is not None
    assert dict(zip(BASE_UNITS, unit.exponents)) == {b: expected.get(b, 0) for b in BASE_UNITS}


def test_prefixes_and_factors_and_unreadable_names():
    assert parse_unit("ms").factor == pytest.approx(1e-3) and parse_unit("ms").exponents[2] == 1
    assert parse_unit("deg").factor == pytest.approx(math.pi / 180)
    assert parse_unit("kN").factor == pytest.approx(1e3)
    for name in ("furlong", "rad/", "m s", "", "N.(s)", "kkg"):
        assert parse_unit(name) is None, name


@pytest.fixture(scope="module")
def exported(built_fmus, tmp_path_factory):
    """The paper loop at rho = 0.12 with a changed plant mass, exported; and the system."""
    system = paper_system(built_fmus).replace(stop_time=2.0, algorithm="jacobi", output_interval=5e-4)
    system = system.with_parameters({"controller.rho": 0.12, "plant.m1": 0.55})
    path = export_ssp(system, tmp_path_factory.mktemp("ssp") / "loop.ssp")
    with zipfile.ZipFile(path) as archive:
        root = ET.fromstring(archive.read("SystemStructure.ssd"))
    return system, path, root


@pytest.mark.fmu
def test_every_connector_unit_is_declared_with_its_base_unit(exported):
    from fmpy.ssp.ssd import read_ssd

    system, path, root = exported
    read_ssd(str(path), validate=True)  # the SSP 1.0 schema, Units and DefaultExperiment included
    declared = {unit.get("name"): unit.find(f"{SSC}BaseUnit").attrib for unit in root.iter(f"{SSC}Unit")}
    used = {element.get("unit") for element in root.iter(f"{SSC}Real") if element.get("unit")}
    expected_units = {v.unit for spec in system.instances for v in spec.model.variables
                      if v.type == "Real" and v.unit and v.causality in ("input", "output", "parameter")}
    assert used == expected_units and set(declared) == used
    assert declared["rad/s2"] == {"rad": "1", "s": "-2"}
    assert declared["N"] == {"kg": "1", "m": "1", "s": "-2"}
    assert declared["1"] == {}


@pytest.mark.fmu
def test_default_experiment_carries_the_times_and_the_step_annotation(exported):
    system, _, root = exported
    experiment = root.find(f"{SSD}DefaultExperiment")
    assert float(experiment.get("startTime")) == 0.0 and float(experiment.get("stopTime")) == 2.0
    (annotation,) = experiment.iter(f"{SSC}Annotation")
    assert annotation.get("type") == ANNOTATION_TYPE
    (master,) = list(annotation)
    assert float(master.get("stepSize")) == system.step_size == 5e-4
    assert master.get("algorithm") == "jacobi"
    assert {i.get("name"): i.get("stepMultiple") for i in master} == {"plant": "1", "controller": "1"}


@pytest.mark.fmu
def test_every_component_parameter_set_has_the_one_name(exported):
    system, _, root = exported
    sets = list(root.iter(f"{SSV}ParameterSet"))
    assert len(sets) == len(system.instances) and {s.get("name") for s in sets} == {PARAMETER_SET}
    values = {p.get("name"): p[0].get("value") for s in sets for p in s.iter(f"{SSV}Parameter")}
    assert values["rho"] == "0.12" and values["m1"] == "0.55"


@pytest.mark.fmu
def test_ecos_runs_the_exported_package_as_our_jacobi_master(exported):
    """ecos applies the one named set to both components and matches our Jacobi run."""
    ecospy = _import_ecospy()
    system, path, _ = exported
    h = system.step_size
    steps = round(1.0 / h)
    simulation = ecospy.EcosSimulation(ssp_path=str(path), step_size=h)
    simulation.init(parameter_set=PARAMETER_SET)
    rows = []
    for _ in range(steps):
        simulation.step(1)
        rows.append([simulation.get_real(f"plant::{n}") for n in STATES])
    rho = simulation.get_real("controller::rho")
    m1 = simulation.get_real("plant::m1")
    simulation.terminate()
    simulation.free()
    assert (rho, m1) == (0.12, 0.55)  # both components got their values from the one set

    ours = cosim.simulate(system.replace(stop_time=steps * h))
    assert ours.completed, ours.error
    expected = np.column_stack([ours[f"plant.{n}"][1:] for n in STATES])
    np.testing.assert_allclose(np.array(rows), expected, rtol=0, atol=1e-12)
    assert np.ptp(expected[:, 0]) > 1e-2  # the loop moved


def _ecos_command_line_tool(tmp_path):
    """ecos's own C++ command-line host, shipped in the ecospy wheel (made executable in a copy)."""
    ecospy = _import_ecospy()
    import shutil
    from pathlib import Path

    binaries = Path(ecospy.__file__).parent / "binaries"
    folder = tmp_path / "ecos-bin"
    folder.mkdir()
    for name in ("ecos", "libecosc.so"):
        shutil.copy2(binaries / name, folder / name)
    (folder / "ecos").chmod(0o755)
    return folder / "ecos"


@pytest.mark.fmu
def test_ecos_command_line_tool_runs_the_exported_package(exported, tmp_path):
    """A native host (C++, no Python in the process) runs the package through the FMUs' launcher.

    ecos writes its CSV with six decimals, so the comparison with our Jacobi run is to that
    rounding (5e-7), not to 1e-12 as through ecospy above.
    """
    import csv
    import subprocess

    system, path, _ = exported
    ecos = _ecos_command_line_tool(tmp_path)
    work = tmp_path / "ecos-run"
    work.mkdir()
    stop = 1.0
    process = subprocess.run(
        [str(ecos), "simulate", "--path", str(path), "--stopTime", repr(stop), "--stepSize", repr(system.step_size),
         "--parameterSet", PARAMETER_SET, "--noParallel"],
        cwd=work, env={"PATH": "/usr/bin:/bin"}, capture_output=True, text=True, timeout=300)
    assert process.returncode == 0, process.stdout[-2000:] + process.stderr[-2000:]
    with open(work / f"{path.stem}.csv", newline="") as stream:
        rows = list(csv.reader(stream))
    header = [name.strip() for name in rows[0]]
    table = np.array([[float(value) for value in row] for row in rows[1:]])
    column = {name: table[:, i] for i, name in enumerate(header)}

    ours = cosim.simulate(system.replace(stop_time=stop))
    assert ours.completed, ours.error
    times = column["time"]
    index = np.rint(times / system.step_size).astype(int)
    assert index[0] == 0 and len(index) >= round(stop / system.step_size) - 1
    for name in STATES:
        np.testing.assert_allclose(column[f"plant::{name}[REAL]"], ours[f"plant.{name}"][index], rtol=0, atol=6e-7,
                                   err_msg=name)
    assert column["controller::rho[REAL]"][0] == 0.12 and column["plant::m1[REAL]"][0] == 0.55
