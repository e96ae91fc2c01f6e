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
    # package cosim itself; nothing else of cosim nor any other project package may follow
    loaded = json.loads(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                                       text=True).stdout)
    foreign = [name for name in loaded
               if (name.startswith("cosim.") and not name.startswith("cosim.master"))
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
