"""Benchmark: where the co-simulation's extra time per step goes, layer by layer.

Run:  python bench/bench_adapters.py [--steps 4000] [--repeats 5]

Steps the paper's loop (Gauss-Seidel, controller then plant, h = 0.5 ms) three ways,
interleaved in one process, best of ``--repeats``:

* ``fmu_src``: the plain-Python models through their per-step calls (``advance``), as
  the monolithic loop and the adapters call them;
* ``adapters in process``: the two pythonfmu slave classes (source tree, no FMI binary),
  driven through their ``set_real`` / ``do_step`` / ``get_real`` methods exactly as the
  pythonfmu C wrapper calls them, once per FMU per step;
* the difference is the adapters' own cost (argument checks, conversions, outputs);
* ``adapters in process, models stubbed``: the same with the two model calls of a step
  returning a fixed result: the adapters' cost by itself.

What is left between this and ``bench/bench_master.py --paper`` is the FMI boundary:
the pythonfmu C wrapper, ctypes and the master.
"""
from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

from controller_fmu.rnfc_controller import RNFCController as ControllerSlave
from fmu_src.pendulum import PendulumModel, PendulumStepper
from fmu_src.rnfc import RNFCController
from plant_fmu.pendulum_plant import PendulumPlant as PlantSlave

H = 5e-4
STATES = ("q1", "dq1", "q2", "dq2")


def time_models(steps: int) -> float:
    controller = RNFCController()
    plant = PendulumStepper(PendulumModel(), np.array([0.2, 0.0, 0.2, 0.0]))
    x = tuple(plant.x.tolist())
    start = time.perf_counter()
    for k in range(steps):  # the per-step calls the adapters make
        t = k * H
        sample = controller.advance(t, H, x)
        x = plant.advance(sample[0], sample[1], H, t)
    return (time.perf_counter() - start) / steps


def time_adapters(steps: int) -> float:
    plant = PlantSlave(instance_name="plant", resources=None)
    controller = ControllerSlave(instance_name="controller", resources=None)
    for slave in (plant, controller):
        slave.setup_experiment(0.0)
        slave.enter_initialization_mode()
        slave.exit_initialization_mode()
    plant_vr = {v.name: v.value_reference for v in plant.vars.values()}
    ctrl_vr = {v.name: v.value_reference for v in controller.vars.values()}
    x_out = [plant_vr[n] for n in STATES]
    u_in = [plant_vr["u1"], plant_vr["u2"]]
    x_in = [ctrl_vr[n] for n in STATES]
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


@contextlib.contextmanager
def models_stubbed():
    """The adapters' model calls (RNFCController.advance, PendulumStepper.advance) return a fixed result."""
    sample = RNFCController().control_sample(0.0, [0.2, 0.0, 0.2, 0.0])
    state = (0.2, 0.0, 0.2, 0.0)
    saved = RNFCController.advance, PendulumStepper.advance
    RNFCController.advance = lambda self, t, h, x, reference=None: sample
    PendulumStepper.advance = lambda self, u1, u2, h, t=None: state
    try:
        yield
    finally:
        RNFCController.advance, PendulumStepper.advance = saved


def time_adapters_stubbed(steps: int) -> float:
    with models_stubbed():
        return time_adapters(steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    paths = {"fmu_src": time_models, "adapters in process": time_adapters,
             "adapters in process, models stubbed": time_adapters_stubbed}
    best = dict.fromkeys(paths, float("inf"))
    for _ in range(args.repeats):
        for name, measure in paths.items():
            best[name] = min(best[name], measure(args.steps))
    print(f"# paper loop, h = {H} s, {args.steps} steps, best of {args.repeats}")
    print("| path | per base step (us) | ratio to fmu_src |")
    print("|---|---:|---:|")
    for name, seconds in best.items():
        print(f"| {name} | {seconds * 1e6:.1f} | {seconds / best['fmu_src']:.3f} |")


if __name__ == "__main__":
    main()
