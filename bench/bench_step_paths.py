"""Benchmark: the cost of one closed-loop step, this checkout against another, layer by layer.

Run (from the repository root, venv active; OTHER is a checkout of another version, e.g.
main as a git worktree, with its own venv in OTHER/.venv):

    python bench/bench_step_paths.py --other OTHER [--repeats 5] [--steps 4000]

Both versions are measured side by side in one run: each repeat starts one child process
per version, alternating, and each child imports its own version's ``fmu_src``, ``cosim``
and FMUs (built into a temporary folder by that version's ``cosim.fmus.build``) and
measures every path below once; the table gives the best of ``--repeats`` per path and
version, and the ratio new / old.  The paths, all on the paper's loop (Gauss-Seidel,
controller then plant, h = 0.5 ms, 625 rules unless said otherwise):

* ``monolithic``: ``fmu_src.closed_loop.simulate_sampled`` over 2 s, a sample every 10
  steps (as experiments/paper.toml records);
* ``models``: the two fmu_src models stepped directly, through the per-step calls the loop
  uses (``advance`` where it exists, ``step`` otherwise);
* ``controller N`` / ``plant N``: the same loop at N = 3^4, 5^4, 7^4, 9^4 rules, the time
  split between the controller's and the plant's call;
* ``adapters``: the two adapter classes (source tree, no FMI binary) driven through
  ``set_real`` / ``do_step`` / ``get_real`` as the pythonfmu C wrapper calls them;
* ``adapters, models stubbed``: the same with the fmu_src calls of a step replaced by
  stubs that return a fixed result: what the adapters cost by themselves;
* ``co-simulation``: both FMUs through the master (``cosim.simulate``) over 2 s (best of 3
  runs in each child);
* ``co-simulation, models stubbed``: the same FMUs with the model calls stubbed out inside
  their bundles: the floor of the FMI boundary, pythonfmu and the adapters.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

H = 5e-4
RULE_COUNTS = (3, 5, 7, 9)


# ------------------------------------------------------------------ child: one version
def _stepping(controller, plant):
    """The per-step calls of this version: (controller call -> u pair, plant call)."""
    if hasattr(controller, "advance"):
        def control(t, x):
            return controller.advance(t, H, x)

        def plant_step(u, t):
            return plant.advance(u[0], u[1], H, t)
    else:
        def control(t, x):
            return controller.step(t, H, x).u

        def plant_step(u, t):
            plant.step(u, H, t=t)
            return plant.x
    return control, plant_step


def _models(mf_count: int, steps: int) -> tuple[float, float]:
    import numpy as np
    from fmu_src.pendulum import PendulumModel, PendulumStepper
    from fmu_src.rnfc import RNFCController, RNFCParameters

    controller = RNFCController(RNFCParameters(mf_count=mf_count))
    plant = PendulumStepper(PendulumModel(), np.array([0.2, 0.0, 0.2, 0.0]))
    control, plant_step = _stepping(controller, plant)
    x = plant.x if not hasattr(plant, "advance") else tuple(plant.x.tolist())
    clock = time.perf_counter
    control_time = plant_time = 0.0
    for k in range(steps):
        t = k * H
        t_a = clock()
        u = control(t, x)
        t_b = clock()
        x = plant_step(u, t)
        t_c = clock()
        control_time += t_b - t_a
        plant_time += t_c - t_b
    return control_time / steps, plant_time / steps


def _adapters(steps: int) -> float:
    from controller_fmu.rnfc_controller import RNFCController as ControllerSlave
    from plant_fmu.pendulum_plant import PendulumPlant as PlantSlave

    plant = PlantSlave(instance_name="plant", resources=None)
    controller = ControllerSlave(instance_name="controller", resources=None)
    for slave in (plant, controller):
        slave.setup_experiment(0.0)
        slave.enter_initialization_mode()
        slave.exit_initialization_mode()
    plant_vr = {v.name: v.value_reference for v in plant.vars.values()}
    ctrl_vr = {v.name: v.value_reference for v in controller.vars.values()}
    x_out = [plant_vr[n] for n in ("q1", "dq1", "q2", "dq2")]
    u_in = [plant_vr["u1"], plant_vr["u2"]]
    x_in = [ctrl_vr[n] for n in ("q1", "dq1", "q2", "dq2")]
    u_out = [ctrl_vr["u1"], ctrl_vr["u2"]]
    x = plant.get_real(x_out)
    start = time.perf_counter()
    for k in range(steps):
        t = k * H
        controller.set_real(x_in, x)
        controller.do_step(t, H)
        plant.set_real(u_in, controller.get_real(u_out))
        plant.do_step(t, H)
        x = plant.get_real(x_out)
    return (time.perf_counter() - start) / steps


def _stub_models(rnfc_module, pendulum_module) -> None:
    """Replace the per-step model calls of a step by stubs returning a fixed result."""
    controller_class, stepper_class = rnfc_module.RNFCController, pendulum_module.PendulumStepper
    probe = controller_class()
    if hasattr(controller_class, "advance"):
        sample = probe.control_sample(0.0, [0.2, 0.0, 0.2, 0.0])
        controller_class.advance = lambda self, t, h, x, reference=None: sample
        state = (0.2, 0.0, 0.2, 0.0)
        stepper_class.advance = lambda self, u1, u2, h, t=None: state
    else:
        out = probe.control(0.0, [0.2, 0.0, 0.2, 0.0])
        controller_class.step = lambda self, t, h, x, reference=None: out

        def step(self, u, h, *, t=None):
            return self.x
        stepper_class.step = step


def _stub_bundles(fmu_dir: Path) -> None:
    """Stub the model calls inside the bundles of the FMUs in `fmu_dir` (before they load)."""
    import importlib
    import zipfile

    packages = {}
    for model in ("PendulumPlant", "RNFCController"):
        unzipped = Path(tempfile.mkdtemp(prefix=f"bench-{model}-"))
        with zipfile.ZipFile(fmu_dir / f"{model}.fmu") as archive:
            archive.extractall(unzipped)
        resources = unzipped / "resources"
        sys.path.insert(0, str(resources))
        packages[model] = json.loads((resources / "build-info.json").read_text())["package"]
    # the FMUs import these very modules (one sys.modules per process): patch them first
    plant_package, controller_package = packages["PendulumPlant"], packages["RNFCController"]
    _stub_models(importlib.import_module(f"{plant_package}.rnfc"),
                 importlib.import_module(f"{plant_package}.pendulum"))
    _stub_models(importlib.import_module(f"{controller_package}.rnfc"),
                 importlib.import_module(f"{controller_package}.pendulum"))


def _cosim_system(fmu_dir: Path):
    """experiments/paper.toml over 2 s with the FMUs of `fmu_dir`."""
    import cosim

    root = Path(cosim.__file__).resolve().parent.parent
    system = cosim.load_system(root / "experiments" / "paper.toml",
                               fmu_paths={"plant": fmu_dir / "PendulumPlant.fmu",
                                          "controller": fmu_dir / "RNFCController.fmu"})
    return system.replace(stop_time=2.0)


def _cosim(fmu_dir: Path, *, stubbed: bool) -> float:
    import cosim

    if stubbed:
        _stub_bundles(fmu_dir)
    system = _cosim_system(fmu_dir)
    cosim.simulate(system.replace(stop_time=0.05))  # warm-up: extraction, imports
    best = math.inf
    for _ in range(3):  # a process costs more than a run: the best of 3 runs in each
        start = time.perf_counter()
        result = cosim.simulate(system)
        best = min(best, time.perf_counter() - start)
        if not result.completed:
            raise RuntimeError(result.error)
    return best / 4000


def _monolithic() -> float:
    from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_sampled

    scheme = SamplingScheme(step_size=H, stop_time=2.0, coupling="gauss-seidel", record_every=10)
    start = time.perf_counter()
    trace = simulate_sampled(ClosedLoopSetup(), scheme)
    seconds = time.perf_counter() - start
    if not trace.completed:
        raise RuntimeError(trace.message)
    return seconds / scheme.n_steps


def child(fmu_dir: Path, steps: int, what: str) -> dict[str, float]:
    """Measure this interpreter's version once; seconds per base step by path."""
    # the co-simulations and the stubs each get a process of their own (stubs patch
    # modules; a co-simulation should not inherit the state of the other measurements)
    if what == "cosim":
        return {"co-simulation": _cosim(fmu_dir, stubbed=False)}
    if what == "cosim-stubbed":
        return {"co-simulation, models stubbed": _cosim(fmu_dir, stubbed=True)}
    if what == "adapters-stubbed":
        import fmu_src.pendulum
        import fmu_src.rnfc

        _stub_models(fmu_src.rnfc, fmu_src.pendulum)
        return {"adapters, models stubbed": _adapters(steps)}
    times = {"monolithic": _monolithic()}
    control, plant = _models(5, steps)
    times["models"] = control + plant
    for count in RULE_COUNTS:
        control, plant = _models(count, steps)
        times[f"controller {count ** 4}"] = control
        times[f"plant {count ** 4}"] = plant
    times["adapters"] = _adapters(steps)
    return times


# ------------------------------------------------------------------ driver
def _build(python: str, cwd: Path, out: Path) -> None:
    # in the version's own folder: ``python -c`` imports from the working directory first
    code = f"from cosim.fmus.build import build_fmus; build_fmus({str(out)!r}, force=True)"
    subprocess.run([python, "-c", code], check=True, capture_output=True, cwd=cwd)


def _run_child(python: str, cwd: Path, fmu_dir: Path, steps: int, what: str) -> dict[str, float]:
    completed = subprocess.run([python, str(Path(__file__).resolve()), "--child", str(fmu_dir),
                                "--steps", str(steps), "--what", what],
                               check=True, capture_output=True, text=True, cwd=cwd)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--other", type=Path, help="checkout of the version to compare with (its .venv is used)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--what", default="all", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(args.child, args.steps, args.what)))
        return 0
    if args.other is None:
        parser.error("--other is required")
    here = Path(__file__).resolve().parent.parent
    versions = {"old": (str(args.other.resolve() / ".venv" / "bin" / "python"), args.other.resolve()),
                "new": (sys.executable, here)}
    best: dict[str, dict[str, float]] = {"old": {}, "new": {}}
    with tempfile.TemporaryDirectory(prefix="bench-step-paths-") as tmp:
        fmus = {}
        for name, (python, cwd) in versions.items():
            fmus[name] = Path(tmp) / name
            _build(python, cwd, fmus[name])
        for repeat in range(args.repeats):
            order = ("old", "new") if repeat % 2 == 0 else ("new", "old")
            for what in ("all", "adapters-stubbed", "cosim", "cosim-stubbed"):
                for name in order:
                    python, cwd = versions[name]
                    for path, seconds in _run_child(python, cwd, fmus[name], args.steps, what).items():
                        best[name][path] = min(best[name].get(path, math.inf), seconds)
            print(f"repeat {repeat + 1} of {args.repeats} done", file=sys.stderr)
    print(f"# paper loop, h = {H} s, best of {args.repeats} per path, versions interleaved; us per base step")
    print("| path | old (us) | new (us) | new / old |")
    print("|---|---:|---:|---:|")
    for path in best["new"]:
        old, new = best["old"].get(path, math.nan) * 1e6, best["new"][path] * 1e6
        print(f"| {path} | {old:.1f} | {new:.1f} | {new / old:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
