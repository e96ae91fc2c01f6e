"""The FMUs from the outside: build (hashing, skipping, names), fmpy validate, a second importer."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

pytestmark = pytest.mark.fmu


def test_fmpy_validate_reports_no_problems(built_fmus):
    from fmpy.validation import validate_fmu

    for name, path in built_fmus.items():
        assert validate_fmu(str(path)) == [], name


def test_build_records_hash_version_and_unique_names(built_fmus):
    from cosim import __version__
    from cosim.fmu_build import FMU_SPECS, source_hash

    seen = set()
    for spec in FMU_SPECS:
        with zipfile.ZipFile(built_fmus[spec.model]) as archive:
            info = json.loads(archive.read("resources/build-info.json"))
            description = archive.read("modelDescription.xml").decode()
            module = archive.read("resources/slavemodule.txt").decode().strip()
            names = archive.namelist()
        digest, _ = source_hash(spec)
        assert info["source_hash"] == digest
        assert info["project_version"] == __version__
        assert f'guid="{info["guid"]}"' in description
        assert f"source sha256 {digest}" in description and f'version="{__version__}"' in description
        assert module == info["module"] == f"{spec.prefix}_{digest[:8]}"
        assert f"resources/{info['package']}/fmi_common.py" in names
        assert 'canGetAndSetFMUstate="true"' in description and 'canSerializeFMUstate="true"' in description
        seen.update((info["module"], info["package"]))
    assert len(seen) == 4


def test_rebuild_is_skipped_and_guid_is_stable(built_fmus, tmp_path):
    from cosim.fmu_build import build_fmus, read_build_info

    first = build_fmus(tmp_path)
    stamps = {name: path.stat().st_mtime_ns for name, path in first.items()}
    again = build_fmus(tmp_path)
    assert {name: path.stat().st_mtime_ns for name, path in again.items()} == stamps
    for name in first:  # same sources -> same GUID as the session build
        assert read_build_info(first[name])["guid"] == read_build_info(built_fmus[name])["guid"]
    forced = build_fmus(tmp_path, force=True)
    assert all(forced[name].stat().st_mtime_ns >= stamps[name] for name in forced)


def test_slave_generation_refuses_unrewritable_imports():
    from cosim.fmu_build import _generate_slave

    with pytest.raises(RuntimeError, match="cannot rewrite"):
        _generate_slave("import fmu_src.pendulum\nBUILD_INFO = None\n", package="p", adapter_package="plant_fmu",
                        info={})
    with pytest.raises(RuntimeError, match="BUILD_INFO = None"):
        _generate_slave("x = 1\n", package="p", adapter_package="plant_fmu", info={})


def test_build_command(tmp_path, monkeypatch, built_fmus):
    from cosim.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["build"]) == 0
    assert (tmp_path / "build" / "fmus" / "PendulumPlant.fmu").is_file()
    assert (tmp_path / "build" / "fmus" / "RNFCController.fmu").is_file()


def test_second_importer_ecospy_runs_the_closed_loop(built_fmus):
    """ecospy (Vico/ecos, not fmpy) runs plant + controller; compare with fmu_src stepped alike."""
    ecospy = pytest.importorskip("ecospy")
    from fmu_src.pendulum import PendulumModel, PendulumStepper
    from fmu_src.rnfc import RNFCController, RNFCParameters

    structure = ecospy.EcosSimulationStructure()
    structure.add_model("plant", str(built_fmus["PendulumPlant"]))
    structure.add_model("controller", str(built_fmus["RNFCController"]))
    for name in ("q1", "dq1", "q2", "dq2"):
        structure.make_real_connection(f"plant::{name}", f"controller::{name}")
    for name in ("u1", "u2"):
        structure.make_real_connection(f"controller::{name}", f"plant::{name}")
    structure.add_parameter_set("design", {"controller::rho": 0.12})
    h, steps = 1e-3, 100
    simulation = ecospy.EcosSimulation(structure=structure, step_size=h)
    simulation.init(parameter_set="design")
    simulation.step(steps)
    got = np.array([simulation.get_real(f"plant::{n}") for n in ("q1", "dq1", "q2", "dq2")])
    ise = simulation.get_real("controller::ise1")
    simulation.terminate()
    simulation.free()

    # Jacobi with both FMUs stepping every h: the controller samples the plant state at t
    plant = PendulumStepper(PendulumModel(), (0.2, 0.0, 0.2, 0.0))
    controller = RNFCController(RNFCParameters(rho=0.12))
    x = plant.x
    for k in range(steps):
        u = controller.step(k * h, h, x).u
        x = plant.step(u, h, t=k * h)
    # ecos's exchange order is not exactly this Jacobi scheme (measured: 1.5e-4 rad apart
    # after 0.1 s); open loop the pendulum would be 0.1 rad further out, so this still
    # shows that ecos ran both FMUs with the connections and the parameter set
    np.testing.assert_allclose(got, x, atol=1e-3)
    assert ise == pytest.approx(controller.ise[0], rel=0.05)
