"""Benchmark: cost of the pendulum right-hand side and of one RK4 substep.

Run:  python bench/bench_pendulum.py [--steps 20000] [--repeats 5]

Prints a Markdown table (for BENCHMARKS.md), best of the repeats, microseconds per call:
the public numpy `PendulumModel.rhs`, the scalar fast path `scalar_rhs`, and
`PendulumStepper.step` at the paper's communication step h = 0.5 ms with
max_substep = 1e-3 s (one RK4 substep, as in a 20 s co-simulation run: 40,000 steps),
with the disturbance on.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from fmu_src.pendulum import PendulumModel, PendulumParameters, PendulumStepper, StepperSettings

H = 5e-4


def _time_public_rhs(model, steps):
    x, u = np.array([0.2, 0.1, 0.2, -0.1]), np.array([0.3, -0.2])
    start = time.perf_counter()
    for k in range(steps):
        model.rhs(k * H, x, u)
    return (time.perf_counter() - start) / steps


def _time_scalar_rhs(model, steps):
    rhs = model.scalar_rhs
    start = time.perf_counter()
    for k in range(steps):
        rhs(k * H, 0.2, 0.1, 0.2, -0.1, 0.3, -0.2)
    return (time.perf_counter() - start) / steps


def _time_stepper(model, steps, method):
    stepper = PendulumStepper(
        model, np.array([0.2, 0.0, 0.2, 0.0]), settings=StepperSettings(method=method, max_substep=1e-3)
    )
    u = [0.0, 0.0]
    start = time.perf_counter()
    for k in range(steps):
        stepper.step(u, H, t=k * H)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    model = PendulumModel(PendulumParameters())
    rows = [
        ("public numpy rhs", lambda: _time_public_rhs(model, args.steps)),
        ("scalar_rhs (fast path)", lambda: _time_scalar_rhs(model, args.steps)),
        ("stepper.step, RK4, 1 substep", lambda: _time_stepper(model, args.steps, "rk4")),
        ("stepper.step, adaptive DOP853", lambda: _time_stepper(model, args.steps // 20, "adaptive")),
    ]
    print(f"pendulum cost, h = {H} s, {args.steps} calls, best of {args.repeats}\n")
    print("| what | us per call |")
    print("|---|---:|")
    for label, measure in rows:
        best = min(measure() for _ in range(args.repeats))
        print(f"| {label} | {best * 1e6:.2f} |")


if __name__ == "__main__":
    main()
