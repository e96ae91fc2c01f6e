"""Convergence of the sampled closed loop to the continuous-time loop as h -> 0.

For each rho, the paper's closed loop (experiments/paper.toml set-up, via
``cosim.traces.generators.case_system``) is run with
:func:`fmu_src.closed_loop.simulate_sampled` -- the same discretisation as the
FMU co-simulation, which tests/test_reference_traces.py shows agree to rounding
error -- at h = 0.5 ms / 2^j, and compared with
:func:`fmu_src.closed_loop.simulate_continuous` (DOP853, rtol 1e-10, atol 1e-12)
on a 10 ms grid.  With ``--master`` the first three steps are also
co-simulated with freshly built FMUs through the master (one child process per
run), as in tests/test_convergence.py.

Error measures: E_q = max_t max_i |q_i(t) - q_i^c(t)| (rad); E_ise = max_i
|ise_i(T) - ise_i^c(T)| (rad^2 s).  Observed order p = log2(E(h) / E(h/2)).

Run:  python bench/bench_convergence.py [--stop-time 2] [--rho 0.04 0.08 0.12]
      [--levels 4] [--master]
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cosim.traces.generators import (case_system, case_system_data, controller_parameters_from_fmu,
                                    plant_parameters_from_fmu)
from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_continuous, simulate_sampled

SAMPLE_INTERVAL = 0.01


def _setup(system, rho):
    plant, x0, stepper = plant_parameters_from_fmu(system["instances"]["plant"]["parameters"])
    values = {**system["instances"]["controller"]["parameters"], "rho": rho}
    return ClosedLoopSetup(plant=plant, controller=controller_parameters_from_fmu(values),
                           initial_state=x0, stepper=stepper)


def _errors(q, ise_end, continuous):
    return (float(np.max(np.abs(q - continuous.state[:, [0, 2]]))),
            float(np.max(np.abs(ise_end - continuous.ise[-1]))))


def _orders(values):
    return [math.nan] + [math.log2(a / b) for a, b in zip(values, values[1:])]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stop-time", type=float, default=2.0)
    parser.add_argument("--rho", type=float, nargs="+", default=[0.04, 0.08, 0.12])
    parser.add_argument("--levels", type=int, default=4, help="h = 0.5 ms / 2^j, j < levels")
    parser.add_argument("--master", action="store_true", help="also co-simulate with the FMUs")
    args = parser.parse_args(argv)
    system = case_system("ClosedLoopRho004")
    steps = [5e-4 / 2 ** j for j in range(args.levels)]
    print(f"closed loop of experiments/paper.toml over {args.stop_time:g} s; errors on a "
          f"{SAMPLE_INTERVAL * 1e3:g} ms grid against simulate_continuous (DOP853, rtol 1e-10)\n")
    print("| rho | path | h (ms) | E_q (rad) | order | E_ise (rad^2 s) | order | wall (s) |")
    print("|---|---|---|---|---|---|---|---|")
    fmus = None
    for rho in args.rho:
        setup = _setup(system, rho)
        start = time.perf_counter()
        continuous = simulate_continuous(setup, stop_time=args.stop_time, sample_interval=SAMPLE_INTERVAL,
                                         rtol=1e-10, atol=1e-12)
        continuous_wall = time.perf_counter() - start
        if not continuous.completed:
            print(f"| {rho:g} | continuous failed: {continuous.message} |")
            continue
        rows = []
        for h in steps:
            start = time.perf_counter()
            trace = simulate_sampled(setup, SamplingScheme(
                step_size=h, stop_time=args.stop_time, coupling="gauss-seidel",
                order=("controller", "plant"), record_every=int(round(SAMPLE_INTERVAL / h))))
            wall = time.perf_counter() - start
            rows.append(("simulate_sampled", h, *_errors(trace.state[:, [0, 2]], trace.ise[-1], continuous), wall))
        if args.master:
            sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
            from trace_support import simulate_isolated
            from cosim.fmus.build import build_fmus
            work = Path(tempfile.mkdtemp(prefix="bench-convergence-"))
            if fmus is None:
                fmus = build_fmus(work / "fmus", force=True)
            for h in steps[:3]:
                experiment = {**system["experiment"], "step_size": h, "stop_time": args.stop_time,
                              "output_interval": SAMPLE_INTERVAL}
                instances = {**system["instances"], "controller": {
                    **system["instances"]["controller"],
                    "parameters": {**system["instances"]["controller"]["parameters"], "rho": rho}}}
                data = case_system_data({"system": {**system, "experiment": experiment, "instances": instances}},
                                        fmus, record=["plant.q1", "plant.q2", "controller.ise1", "controller.ise2"])
                result, wall = simulate_isolated(data, work, tag=f"rho{rho:g}_h{h:g}")
                q = np.column_stack([result.column("plant.q1"), result.column("plant.q2")])
                ise = np.array([result.column("controller.ise1")[-1], result.column("controller.ise2")[-1]])
                rows.append(("master + FMUs", h, *_errors(q, ise, continuous), wall))
        for path in dict.fromkeys(row[0] for row in rows):
            selected = [row for row in rows if row[0] == path]
            q_orders = _orders([row[2] for row in selected])
            ise_orders = _orders([row[3] for row in selected])
            for row, pq, pi in zip(selected, q_orders, ise_orders):
                print(f"| {rho:g} | {path} | {row[1] * 1e3:g} | {row[2]:.3e} | {pq:.3f} | {row[3]:.3e} | "
                      f"{pi:.3f} | {row[4]:.2f} |")
        print(f"| {rho:g} | simulate_continuous | - | - | - | - | - | {continuous_wall:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
