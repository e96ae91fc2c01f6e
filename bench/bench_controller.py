"""Cost of one RNFC controller step (fmu_src.rnfc.RNFCController.advance) against the rule count.

Usage (from the repository root, venv active)::

    python bench/bench_controller.py [--steps 4000] [--repeat 5] [--markdown FILE]

Times ``advance(t, h, x)`` (the per-step call of the closed loop and of the controller
FMU; ``step`` adds the arrays of a ControlOutput) along a short closed-loop-like state
sequence for 3^4, 5^4, 7^4 and 9^4 rules (best of ``--repeat``), the basis
(``matching_degrees``) and ``control_sample`` alone, and prints a cProfile of the
625-rule step.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import re
import time
from pathlib import Path

import numpy as np

from fmu_src.rnfc import RNFCController, RNFCParameters

COUNTS = (3, 5, 7, 9)
H = 5e-4


def _states(steps: int) -> np.ndarray:
    t = H * np.arange(steps)
    return np.column_stack([0.2 * np.cos(t), -0.2 * np.sin(t), 0.2 * np.cos(1.3 * t), -0.26 * np.sin(1.3 * t)])


def trim_paths(text: str) -> str:
    """Profiler output with file names relative to the repository or to site-packages."""
    root = str(Path(__file__).resolve().parent.parent) + "/"
    return re.sub(r"\S*site-packages/", "site-packages/", text.replace(root, ""))


def _best_per_call(fn, steps: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best / steps * 1e6


def measure(count: int, steps: int, repeat: int) -> dict[str, float]:
    xs = _states(steps)
    controller = RNFCController(RNFCParameters(mf_count=count))
    xi = np.empty(controller.n_rules)

    def run_steps():  # the per-step call of the closed loop and the controller FMU
        for k in range(steps):
            controller.advance(k * H, H, xs[k])

    def run_control():
        for k in range(steps):
            controller.control_sample(k * H, xs[k])

    def run_basis():  # what the controller calls: the degrees and their sum
        for k in range(steps):
            controller.basis.matching_degrees(xs[k], xi)

    return {"rules": controller.n_rules,
            "step_us": _best_per_call(run_steps, steps, repeat),
            "control_us": _best_per_call(run_control, steps, repeat),
            "basis_us": _best_per_call(run_basis, steps, repeat)}


def profile_625(steps: int) -> str:
    xs = _states(steps)
    controller = RNFCController()
    profiler = cProfile.Profile()
    profiler.enable()
    for k in range(steps):
        controller.advance(k * H, H, xs[k])
    profiler.disable()
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(15)
    return trim_paths(text.getvalue())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--markdown", help="also write the table and profile to this file")
    args = parser.parse_args()
    rows = [measure(count, args.steps, args.repeat) for count in COUNTS]
    lines = ["| rules | step (us) | control only (us) | basis only (us) | step us per 1000 rules |",
             "| ---: | ---: | ---: | ---: | ---: |"]
    for row in rows:
        lines.append(f"| {row['rules']} | {row['step_us']:.1f} | {row['control_us']:.1f} | "
                     f"{row['basis_us']:.1f} | {row['step_us'] / row['rules'] * 1000:.1f} |")
    table = "\n".join(lines)
    profile = profile_625(args.steps)
    print(table)
    print()
    print(profile)
    if args.markdown:
        with open(args.markdown, "w", encoding="utf-8") as handle:
            handle.write(table + "\n\n```\n" + profile + "```\n")


if __name__ == "__main__":
    main()
