"""Every install mode works: the package lists all its parts, and a non-editable install runs the main job.

The slow test installs the project, not editable, into a fresh virtual environment and runs
``rnfc-cosim paper`` from a folder outside the repository: the paper's system description
must come from the installed package (package data), not from the source tree.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
TOP_LEVEL = ("fmu_src", "fmu_common", "plant_fmu", "controller_fmu", "fmu_launcher", "cosim")


def test_every_package_of_the_source_tree_is_listed():
    """pyproject.toml lists the packages explicitly (for the configs mapping); none may be forgotten."""
    found = set()
    for top in TOP_LEVEL:
        for init in (ROOT / top).rglob("__init__.py"):
            found.add(".".join(init.parent.relative_to(ROOT).parts))
    setuptools = PYPROJECT["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    assert listed - {"cosim.experiments.configs"} == found
    assert setuptools["package-dir"] == {"cosim.experiments.configs": "experiments"}
    # the controller designs (experiments/designs/pendulum.toml builds RNFCController.fmu) ship too
    assert setuptools["package-data"]["cosim.experiments.configs"] == ["*.toml", "designs/*.toml"]
    assert setuptools["package-data"]["fmu_launcher"] == ["*.c", "*.h"]  # the launcher's C sources
    assert (ROOT / "experiments" / "paper.toml").is_file()
    assert (ROOT / "experiments" / "designs" / "pendulum.toml").is_file()


def test_the_version_is_written_once_and_the_installed_metadata_agrees():
    """pyproject.toml reads the version from cosim/_version.py (cosim.__version__ needs no
    importlib.metadata); the metadata of the install made from it says the same."""
    from importlib import metadata

    import cosim

    assert "version" not in PYPROJECT["project"] and PYPROJECT["project"]["dynamic"] == ["version"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "cosim._version.__version__"}
    assert metadata.version("rnfc-cosim") == cosim.__version__


def test_the_paper_config_is_found_by_the_stated_rule(tmp_path, monkeypatch):
    from cosim.experiments import runner
    from cosim.master.errors import ConfigError

    monkeypatch.chdir(tmp_path)  # the current folder plays no part
    assert runner.find_paper_config() in (runner.PACKAGED_CONFIG, runner.SOURCE_CONFIG)
    given = tmp_path / "mine.toml"
    given.write_text("", encoding="utf-8")
    assert runner.find_paper_config("mine.toml") == Path("mine.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        runner.find_paper_config("missing.toml")
    with pytest.raises(ConfigError, match="needs an instance 'plant'"):
        runner.check_paper_config("mine.toml")


def _copy_source(target: Path) -> Path:
    """The files a build needs, without the working state (.venv, build/, results/, tests/)."""
    ignore = shutil.ignore_patterns(".git", ".venv", "build", "dist", "results", "*.egg-info", "__pycache__",
                                    ".pytest_cache", "tests", "bench")
    shutil.copytree(ROOT, target, ignore=ignore)
    return target


@pytest.mark.slow
def test_a_non_editable_install_runs_the_paper_job_from_any_folder(tmp_path):
    source = _copy_source(tmp_path / "source")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    bin_dir = venv / ("Scripts" if os.name == "nt" else "bin")
    python = bin_dir / "python"
    new_site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                              capture_output=True, text=True, check=True).stdout.strip()
    # The dependencies come from this environment through a path line of a .pth file: such a
    # line adds the folder but does not run the .pth files in it, so this environment's
    # editable install of the project stays invisible there.
    (Path(new_site) / "test-dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", str(source)],
                             capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr
    shutil.rmtree(source)  # the installed copy must not need the source tree

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([str(python), "-c", "import cosim.experiments.runner as r; "
                            "import cosim.fmus.design_file as d; "
                            "print(r.__file__); print(r.find_paper_config()); print(d.find_pendulum_design())"],
                           capture_output=True, text=True, cwd=elsewhere, check=True).stdout.split()
    assert all(Path(path).is_relative_to(venv) for path in where), where  # the controller's design too
    assert where[2].endswith("designs/pendulum.toml"), where
    out = elsewhere / "X"
    done = subprocess.run([str(bin_dir / "rnfc-cosim"), "paper", "--out", "X", "--stop-time", "0.5",
                           "--settle-time", "0.2", "--rho", "0.04", "0.12", "--extra-rho", "--no-ablation",
                           "--jobs", "1"], capture_output=True, text=True, cwd=elsewhere, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("rnfc-cosim paper: wrote fig4_q1.png"), done.stdout
    for name in ("fig4_q1.png", "fig5_q2.png", "fig6_ise.png", "summary.md", "summary.csv", "manifest.json"):
        assert (out / name).is_file(), name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "completed"
    assert Path(manifest["config"]).is_relative_to(venv), manifest["config"]  # the package data
    assert (elsewhere / "build" / "fmus" / "PendulumPlant.fmu").is_file()  # --fmu-dir: relative to the cwd
