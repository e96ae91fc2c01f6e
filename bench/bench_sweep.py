"""Benchmark: throughput of ``rnfc-cosim sweep`` on 1 and 2 local workers, and its overhead per run.

Run:  python bench/bench_sweep.py [--samples 4] [--stop-time 2] [--repeats 2]

The robustness study (``experiments/robustness.toml``) cut to ``--samples`` draws per rho
(3 x samples runs) and ``--stop-time`` seconds, three ways, interleaved per repeat:

* ``loop``: :func:`cosim.simulate` on the same runs one after the other in a fresh process
  (the hand-written loop a user would otherwise write; cold, as a new worker is);
* ``sweep, 1 worker`` and ``sweep, 2 workers``: :func:`cosim.sweep.run_sweep` on a fresh
  local cluster.

Throughput counts the runs' wall time only (first submit to last row); the cluster's
start-up is reported apart.  The overhead per run is the 1-worker sweep's time per run
minus the loop's; the part of it outside the worker's run is the scheduler's.  CPU s/run is
the CPU time of the runs (the loop's process, the workers' run threads): when it is well below
s/run the runs waited for a core, i.e. the machine was shared.  The estimate for the full study
on 64 cores scales the loop's CPU time per simulated second to 20 s runs (a core each) and adds
the scheduler's part of the overhead and the start-up.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cosim.sweep import load_sweep_spec, run_sweep


_LOOP = """
import dataclasses, sys, time
import cosim
from cosim.sweep import load_sweep_spec, sweep_system
samples, stop_time = int(sys.argv[1]), float(sys.argv[2])
spec = load_sweep_spec("robustness.toml").with_samples(samples)
spec = dataclasses.replace(spec, experiment=(("stop_time", stop_time),), settle_time=min(spec.settle_time, stop_time / 2))
system = sweep_system(spec)
points = spec.resolved(system).points()
start, cpu_start = time.perf_counter(), time.process_time()
for point in points:
    result = cosim.simulate(system.with_parameters(point.as_dict()))
    assert result.completed or result.error is not None
print(time.perf_counter() - start, time.process_time() - cpu_start)
"""


def _loop(samples: int, stop_time: float) -> tuple[float, float]:
    """The runs one after the other through cosim.simulate, in a fresh process (cold, like a
    worker: its first run pays the FMU extraction and the imports of the FMUs' code).
    Returns the wall and the CPU seconds of the runs."""
    out = subprocess.run([sys.executable, "-c", _LOOP, str(samples), str(stop_time)], check=True,
                         capture_output=True, text=True)
    wall, cpu = out.stdout.split()[-2:]
    return float(wall), float(cpu)


def _sweep(spec, workers: int, out: Path) -> dict:
    start = time.perf_counter()
    result = run_sweep(spec, out_dir=out, workers=workers, progress=False)
    total = time.perf_counter() - start
    engine = json.loads((out / "sweep.json").read_text())["engine"]
    return {"total": total, "runs": engine["runs_s"], "start": engine["cluster_start_s"],
            "in_workers": engine["worker_run_time_s"], "cpu_in_workers": engine["worker_cpu_time_s"],
            "completed": result.counts["completed"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--stop-time", type=float, default=2.0)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()

    spec = load_sweep_spec("robustness.toml").with_samples(args.samples)
    spec = dataclasses.replace(spec, experiment=(("stop_time", args.stop_time),),
                               settle_time=min(spec.settle_time, args.stop_time / 2))
    runs = spec.run_count
    loops = []
    sweeps = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        loads = [os.getloadavg()[0]]
        for repeat in range(args.repeats):
            loops.append(_loop(args.samples, args.stop_time))
            for workers in ((1, 2) if repeat % 2 == 0 else (2, 1)):  # alternate, so drifts in load cancel
                sweeps[workers].append(_sweep(spec, workers, Path(tmp) / f"w{workers}-{repeat}"))
            loads.append(os.getloadavg()[0])
    pick = {w: min(s, key=lambda r: r["runs"]) for w, s in sweeps.items()}
    loop_wall, loop_cpu = min(loops)
    loop_per_run = loop_wall / runs
    print(f"{runs} runs of {args.stop_time:g} s (robustness.toml, --samples {args.samples}), "
          f"best of {args.repeats}, load average (1 min) " + " / ".join(f"{x:.1f}" for x in loads))
    print(f"{'':24s} {'runs/min':>9s} {'s/run':>7s} {'in worker s/run':>16s} {'CPU s/run':>10s} "
          f"{'cluster start s':>16s} {'total s':>8s}")
    print(f"{'loop (cosim.simulate)':24s} {60 / loop_per_run:9.1f} {loop_per_run:7.2f} {'-':>16s} "
          f"{loop_cpu / runs:10.2f} {'-':>16s} {loop_wall:8.1f}")
    for w in (1, 2):
        r = pick[w]
        print(f"{f'sweep, {w} worker(s)':24s} {60 * runs / r['runs']:9.1f} {r['runs'] / runs:7.2f} "
              f"{r['in_workers'] / runs:16.2f} {r['cpu_in_workers'] / runs:10.2f} {r['start']:16.1f} {r['total']:8.1f}")
    print("every repeat (runs/min, 1 worker | 2 workers): "
          + ", ".join(f"{60 * runs / a['runs']:.1f} | {60 * runs / b['runs']:.1f}" for a, b in zip(sweeps[1], sweeps[2])))
    print("CPU s per run in the workers, every repeat (1 worker | 2 workers): "
          + ", ".join(f"{a['cpu_in_workers'] / runs:.2f} | {b['cpu_in_workers'] / runs:.2f}"
                      for a, b in zip(sweeps[1], sweeps[2])))
    speedup = pick[1]["runs"] / pick[2]["runs"]
    overhead = pick[1]["runs"] / runs - loop_per_run
    in_worker = pick[1]["in_workers"] / runs
    print(f"2 workers / 1 worker throughput: {speedup:.2f} x (per repeat "
          + ", ".join(f"{a['runs'] / b['runs']:.2f}" for a, b in zip(sweeps[1], sweeps[2])) + ")")
    print(f"overhead per run (1-worker sweep - loop): {overhead * 1e3:.0f} ms "
          f"({100 * overhead / loop_per_run:.1f} % of a run); of it outside the worker's run: "
          f"{(pick[1]['runs'] / runs - in_worker) * 1e3:.0f} ms")
    per_20s_run = loop_cpu / runs * 20.0 / args.stop_time  # a core of its own: CPU time is wall time
    outside = max(pick[1]["runs"] / runs - in_worker, 0.0)
    waves = math.ceil(600 / 64)
    estimate = waves * (per_20s_run + outside) + pick[2]["start"]
    print(f"estimate, 600 runs of 20 s on 64 cores: {waves} waves x ({per_20s_run:.1f} s CPU + "
          f"{outside * 1e3:.0f} ms) + start-up {pick[2]['start']:.0f} s = {estimate / 60:.1f} min")

if __name__ == "__main__":
    main()
