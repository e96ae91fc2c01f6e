"""Benchmark: cost of one closed-loop step (plant RK4 step + controller step) against rule count.

Run:  python bench/bench_closed_loop.py [--steps 4000] [--profile]

Prints a Markdown table (for BENCHMARKS.md): microseconds per closed-loop step for
3^4, 5^4, 7^4 and 9^4 rules, measured side by side in one run (best of 5 repeats),
the split between plant and controller, and the cost per rule; with --profile, the
top of a cProfile of the 625-rule loop.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

import numpy as np

from fmu_src.pendulum import PendulumModel, PendulumParameters, PendulumStepper, StepperSettings
from fmu_src.reference import ReferenceTrajectory
from fmu_src.rnfc import RNFCController, RNFCParameters

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_controller import trim_paths  # noqa: E402

H = 5e-4


def _loop(mf_count: int, steps: int):
    model = PendulumModel(PendulumParameters())
    plant = PendulumStepper(model, np.array([0.2, 0.0, 0.2, 0.0]), settings=StepperSettings(max_substep=1e-3))
    controller = RNFCController(RNFCParameters(mf_count=mf_count), reference=ReferenceTrajectory.paper())
    plant_time = ctrl_time = 0.0
    clock = time.perf_counter
    x = tuple(plant.x.tolist())
    # the per-step calls of fmu_src.closed_loop and of the FMUs: floats in, floats out
    for k in range(steps):
        t = k * H
        t_a = clock()
        sample = controller.advance(t, H, x)
        t_b = clock()
        x = plant.advance(sample[0], sample[1], H, t)
        t_c = clock()
        ctrl_time += t_b - t_a
        plant_time += t_c - t_b
    return plant_time / steps, ctrl_time / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()

    print(f"closed-loop step cost, h = {H} s, {args.steps} steps, best of {args.repeats}\n")
    print("| rules | plant RK4 step (us) | controller step (us) | total (us) | controller us/rule |")
    print("|---:|---:|---:|---:|---:|")
    for count in (3, 5, 7, 9):
        best = min((_loop(count, args.steps) for _ in range(args.repeats)), key=sum)
        plant_us, ctrl_us = best[0] * 1e6, best[1] * 1e6
        rules = count ** 4
        print(f"| {count}^4 = {rules} | {plant_us:.1f} | {ctrl_us:.1f} | {plant_us + ctrl_us:.1f} "
              f"| {ctrl_us / rules:.4f} |")

    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        _loop(5, args.steps)
        profiler.disable()
        stream = io.StringIO()
        pstats.Stats(profiler, stream=stream).sort_stats("tottime").print_stats(15)
        print("\n```\n" + trim_paths(stream.getvalue()).strip() + "\n```")


if __name__ == "__main__":
    main()
