"""Benchmark: the paper loop in a native host through the worker processes, against our master in process.

Three loops, each 2 s of experiments/paper.toml (Gauss-Seidel, controller then plant, rho = 0.04,
h = 0.5 ms: 4000 base steps, the outputs read every 10 steps), run interleaved in one session,
best of ``--repeat``; only the stepping loop is timed (not instantiation nor the workers' start):

* ``master, launcher``: ``cosim`` in this process with the FMUs as built (the launcher forwards
  every call to pythonfmu's wrapper);
* ``master, pythonfmu binary``: the same FMUs with pythonfmu's own wrapper put back as the linux64
  binary, i.e. the FMUs as they were before the launcher (the cost of forwarding);
* ``native host, worker``: tests/native_host/host.c (no libpython), each FMU in its worker process.

Run:  python bench/bench_native_host.py [--fmus build/fmus] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from native_host_support import H, compile_host, extract_fmus, paper_loop  # noqa: E402

STEPS = 4000
OUTPUT_EVERY = 10


def _pythonfmu_binary_copy(fmu: Path, out: Path) -> Path:
    """`fmu` with pythonfmu's wrapper as its linux64 binary again (no launcher)."""
    model = fmu.stem
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as target:
        for name in source.namelist():
            if name == f"binaries/linux64/{model}.so":
                continue
            data = source.read(name)
            if name == f"binaries/linux64/{model}_pythonfmu.so":
                name = f"binaries/linux64/{model}.so"
            target.writestr(name, data)
    return out


def time_master(fmus: dict) -> float:
    """Seconds of the master's stepping loop (Execution.run) for the paper loop."""
    import cosim
    from cosim.master.execution import Execution

    config = HERE.parent / "experiments" / "paper.toml"
    system = cosim.load_system(config, fmu_paths={"plant": fmus["PendulumPlant"],
                                                  "controller": fmus["RNFCController"]})
    system = system.replace(stop_time=STEPS * H)
    execution = Execution(system, observers=[])
    try:
        execution.open()
        execution.initialize()
        start = time.perf_counter()
        execution.run()
        elapsed = time.perf_counter() - start
        assert execution.finished
    finally:
        execution.close(None)
    return elapsed


def time_native(host: Path, config: Path) -> float:
    completed = subprocess.run(["env", "-i", "PATH=/usr/local/bin:/usr/bin:/bin", str(host), str(config),
                                "time", str(OUTPUT_EVERY)], capture_output=True, text=True, timeout=600)
    if completed.returncode != 0:
        raise RuntimeError(f"native host failed: {completed.stderr[-2000:]}")
    line = next(line for line in completed.stdout.splitlines() if line.startswith("LOOP_SECONDS"))
    return float(line.split()[1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fmus", type=Path, default=None,
                        help="folder with PendulumPlant.fmu and RNFCController.fmu (default: build afresh)")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-native-") as tmp_name:
        tmp = Path(tmp_name)
        if args.fmus is None:
            from cosim.fmus.build import build_fmus
            built = build_fmus(tmp / "fmus", force=True)
        else:
            built = {model: args.fmus / f"{model}.fmu" for model in ("PendulumPlant", "RNFCController")}
        (tmp / "plain").mkdir()
        plain = {model: _pythonfmu_binary_copy(path, tmp / "plain" / path.name) for model, path in built.items()}
        host = compile_host(shutil.which("cc") or "cc", tmp / "host")
        config = paper_loop(extract_fmus(built, tmp / "unzipped"), rho=0.04, gauss_seidel=True) \
            .write(tmp / "paper.cfg", steps=STEPS)

        loops = {"master, launcher (in process)": lambda: time_master(built),
                 "master, pythonfmu binary (in process)": lambda: time_master(plain),
                 "native C host, worker processes": lambda: time_native(host, config)}
        best = {name: float("inf") for name in loops}
        for _ in range(args.repeat):
            for name, loop in loops.items():
                best[name] = min(best[name], loop())

    reference = best["master, launcher (in process)"]
    print(f"paper loop, Gauss-Seidel, {STEPS} base steps of {H * 1e3:g} ms, outputs read every "
          f"{OUTPUT_EVERY} steps; best of {args.repeat}, interleaved")
    print(f"python {platform.python_version()}, {platform.machine()}, load average "
          f"{os.getloadavg()[0]:.2f}")
    print(f"| loop | total (s) | per base step (us) | ratio to master, launcher |")
    print("|---|---:|---:|---:|")
    for name, seconds in best.items():
        print(f"| {name} | {seconds:.3f} | {seconds / STEPS * 1e6:.1f} | {seconds / reference:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
