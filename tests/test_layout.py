"""The master is a package another project could vendor: it imports nothing of the rest of the project."""
import ast
import json
import subprocess
import sys
from pathlib import Path

MASTER = Path(__file__).resolve().parents[1] / "cosim" / "master"
PROJECT_PACKAGES = ("fmu_src", "fmu_common", "plant_fmu", "controller_fmu")


def test_importing_the_master_alone_loads_no_other_project_module():
    code = (
        "import json, sys\n"
        "import cosim.master\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    # cosim/__init__.py re-exports the master's API, so importing cosim.master loads the
    # package cosim itself (and its version, cosim/_version.py); nothing else of cosim nor any
    # other project package may follow
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                                       text=True).stdout)
    foreign = [name for name in loaded
               if (name.startswith("cosim.") and not name.startswith("cosim.master") and name != "cosim._version")
               or name.split(".")[0] in PROJECT_PACKAGES]
    assert foreign == [], foreign
    assert "cosim.master.execution" in loaded


def test_no_master_module_imports_the_rest_of_the_project():
    offenders = []
    for path in sorted(MASTER.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                names = ["." * node.level + (node.module or "")]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            for name in names:
                # a relative import must stay inside the master (one dot); absolute ones may
                # not name cosim or another project package
                if (name.startswith("..") or name.split(".")[0] in ("cosim",) + PROJECT_PACKAGES):
                    offenders.append(f"{path.name}:{node.lineno}: {name}")
    assert offenders == []


def test_no_master_module_is_over_about_500_lines():
    sizes = {path.name: len(path.read_text(encoding="utf-8").splitlines()) for path in MASTER.glob("*.py")}
    assert max(sizes.values()) <= 520, sizes


def test_what_the_master_knows_about_exporters_lives_in_one_module():
    """Only cosim/master/exporters.py decides by the tool that made an FMU: no other master
    module reads ``generation_tool`` for a decision (passing it to ``exporter_of`` or naming it
    in a log message decides nothing), nor holds pythonfmu's file or symbol names, nor an
    exporter's wording (docstrings aside).  (In-process slaves are pythonfmu classes by
    design: naming pythonfmu is no offence.)"""
    tells = ("slavemodule.txt", "finalizePythonInterpreter", "invalid parameters")
    offenders = []
    for path in sorted(MASTER.glob("*.py")):
        if path.name in ("exporters.py", "results.py", "model_info.py"):
            continue  # results.py records the tool in run.json; model_info.py reads it from the XML
        tree = ast.parse(path.read_text(encoding="utf-8"))
        allowed = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef)) and node.body \
                    and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
                allowed.add(id(node.body[0].value))  # a docstring
            if isinstance(node, ast.Call):
                name = getattr(node.func, "attr", getattr(node.func, "id", ""))
                if name in ("exporter_of", "warning", "info", "debug", "error", "log"):
                    allowed.update(id(inner) for inner in ast.walk(node))
        for node in ast.walk(tree):
            if id(node) in allowed:
                continue
            if isinstance(node, ast.Attribute) and node.attr == "generation_tool":
                offenders.append(f"{path.name}:{node.lineno}: generation_tool")
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                offenders += [f"{path.name}:{node.lineno}: {tell}" for tell in tells if tell in node.value]
    assert offenders == [], offenders


def test_the_exporters_are_keyed_by_the_generation_tool(tmp_path):
    from cosim.master.exporters import GENERIC, PYTHONFMU, RNFC_COSIM, exporter_of

    assert exporter_of("rnfc-cosim 0.4.0 (PythonFMU 0.7.0), source sha256 ab") is RNFC_COSIM
    assert exporter_of("rnfc-cosim (PythonFMU 0.7.0)") is RNFC_COSIM
    assert exporter_of("PythonFMU 0.7.0") is PYTHONFMU
    assert exporter_of("rnfc-cosim tests (C)") is GENERIC and exporter_of(None) is GENERIC
    (tmp_path / "resources").mkdir()
    (tmp_path / "resources" / "slavemodule.txt").write_text("model.py")
    assert exporter_of("a renaming tool", unzip_dir=tmp_path) is PYTHONFMU
    assert RNFC_COSIM.parameter_refusal.search("[ERROR] invalid parameters: rho = -1: must be > 0")
    assert PYTHONFMU.frees_twice_after_fatal and not RNFC_COSIM.frees_twice_after_fatal
    assert not GENERIC.runs_python_in_process and not GENERIC.terminated_after_every_discard
    # FMI 2.0 lets an output declared initial="exact" take a start value: only ours refuse one
    assert GENERIC.outputs_take_start_values and PYTHONFMU.outputs_take_start_values
    assert not RNFC_COSIM.outputs_take_start_values
