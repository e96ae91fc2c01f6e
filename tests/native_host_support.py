"""The native test host (tests/native_host/host.c): compiling it and writing its configuration.

Shared by tests/test_native_host.py and bench/bench_native_host.py.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

HOST_SOURCE = Path(__file__).resolve().parent / "native_host" / "host.c"
H = 0.0005
PLANT_PARAMETERS = {"m0": 1.0, "m1": 0.5, "l": 0.5, "g": 9.81, "q1_0": 0.2, "dq1_0": 0.0, "q2_0": 0.2,
                    "dq2_0": 0.0, "disturbance": True}
CONTROLLER_PARAMETERS = {"rho": 0.12, "q_weight": 10.0, "alpha": 1.0, "gamma": 0.01, "alpha1": 2.0,
                         "alpha2": 1.0, "mf_count": 5, "mf_span": 0.4, "mf_width": 1.0}
CONNECTIONS = [("plant", n, "controller", n) for n in ("q1", "dq1", "q2", "dq2")] + \
              [("controller", n, "plant", n) for n in ("u1", "u2")]



def compile_host(compiler: str, out: Path) -> Path:
    """Compile host.c into `out` (links libdl only: no libpython)."""
    subprocess.run([compiler, "-std=c11", "-O2", "-g", "-Wall", "-Wextra", "-Werror", "-o", str(out),
                    str(HOST_SOURCE), "-ldl"], check=True)
    return out


def extract_fmus(built_fmus: dict, root: Path) -> dict:
    """name -> (unzip dir, model description) of each FMU, extracted under `root`."""
    from fmpy import extract, read_model_description

    result = {}
    for model, path in built_fmus.items():
        directory = root / model
        extract(str(path), str(directory))
        result[model] = (directory, read_model_description(str(path)))
    return result


class Config:
    """Writes the host's configuration file (see host.c)."""

    def __init__(self, fmus: dict):
        self.fmus = fmus
        self.lines: list[str] = []
        self.models: dict[str, str] = {}
        self.recorded: list[str] = []

    def _variable(self, instance: str, name: str):
        description = self.fmus[self.models[instance]][1]
        return next(v for v in description.modelVariables if v.name == name)

    def vr(self, instance: str, name: str) -> int:
        return self._variable(instance, name).valueReference

    def add(self, instance: str, model: str, parameters: dict) -> "Config":
        directory, description = self.fmus[model]
        self.models[instance] = model
        self.lines.append(f"fmu {instance} {directory} {description.coSimulation.modelIdentifier} "
                          f"{description.guid}")
        for name, value in parameters.items():
            variable = self._variable(instance, name)
            kind = {"Real": "real", "Integer": "int", "Boolean": "bool"}[variable.type]
            self.lines.append(f"{kind} {instance} {variable.valueReference} {float(value)!r}")
        return self

    def connect(self, source: str, output: str, target: str, input_: str) -> "Config":
        self.lines.append(f"connect {source} {self.vr(source, output)} {target} {self.vr(target, input_)}")
        return self

    def record_outputs(self, instance: str) -> "Config":
        for variable in self.fmus[self.models[instance]][1].modelVariables:
            if variable.causality == "output":
                self.lines.append(f"record {instance} {variable.valueReference}")
                self.recorded.append(f"{instance}.{variable.name}")
        return self

    def write(self, path: Path, *, steps: int) -> Path:
        path.write_text("\n".join(self.lines + [f"step {H!r} {steps}"]) + "\n", encoding="utf-8")
        return path


def paper_loop(fmus: dict, *, rho: float, gauss_seidel: bool) -> Config:
    """The paper's closed loop (experiments/paper.toml), all outputs recorded.

    Gauss-Seidel steps the controller first, then the plant, as paper.toml orders them.
    """
    config = Config(fmus).add("controller", "RNFCController", {**CONTROLLER_PARAMETERS, "rho": rho}) \
        .add("plant", "PendulumPlant", PLANT_PARAMETERS)
    if gauss_seidel:
        config.lines.append("gauss-seidel")
    for connection in CONNECTIONS:
        config.connect(*connection)
    return config.record_outputs("plant").record_outputs("controller")
