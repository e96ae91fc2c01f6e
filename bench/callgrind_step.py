"""Benchmark: instructions per co-simulated base step of the paper loop, counted by callgrind.

Run (from the repository root, venv active, the FMUs built; needs valgrind and a C compiler
with valgrind's headers):

    python bench/callgrind_step.py [--stubbed] [--fmu-dir build/fmus]

Wall time on a shared machine moves by tens of per cent between runs of the same code;
instruction counts move by a few hundred per base step.  The script runs itself under
``valgrind --tool=callgrind --collect-atstart=no``; there it co-simulates once to warm up
(extraction, imports), then counts only inside two runs of ``cosim.simulate`` (0.1 s and 0.3 s
of the paper loop, switched on and off by callgrind client requests from a small library it
compiles), and prints (count of the 0.3 s run - count of the 0.1 s run) / 400 base steps: the
per-step cost without the set-up.  ``--stubbed`` replaces the models' per-step calls inside
the FMUs' bundles by stubs first, as ``bench_step_paths.py`` does (the floor).
"""
from __future__ import annotations

import argparse
import ctypes
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_MARKER = r"""
#include <valgrind/callgrind.h>
void count_on(void) { CALLGRIND_ZERO_STATS; CALLGRIND_TOGGLE_COLLECT; }
void count_off(void) { CALLGRIND_TOGGLE_COLLECT; CALLGRIND_DUMP_STATS; }
"""


def _under_valgrind(args) -> None:
    """The measured part: runs inside callgrind."""
    sys.path.insert(0, str(ROOT / "bench"))
    import cosim
    from bench_step_paths import _cosim_system, _stub_bundles

    fmu_dir = Path(args.fmu_dir)
    if args.stubbed:
        _stub_bundles(fmu_dir)
    system = _cosim_system(fmu_dir)
    cosim.simulate(system.replace(stop_time=0.05))
    marker = ctypes.PyDLL(args.marker)
    for stop in (0.1, 0.3):
        marker.count_on()
        result = cosim.simulate(system.replace(stop_time=stop))
        marker.count_off()
        if not result.completed:
            raise RuntimeError(result.error)


def _summary(path: Path) -> int:
    for line in path.read_text().splitlines():
        if line.startswith("summary:"):
            return int(line.split()[1])
    raise RuntimeError(f"{path}: no summary line (did callgrind run?)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stubbed", action="store_true", help="stub the models (the floor)")
    parser.add_argument("--fmu-dir", default=str(ROOT / "build" / "fmus"))
    parser.add_argument("--marker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.marker:
        _under_valgrind(args)
        return 0
    with tempfile.TemporaryDirectory(prefix="callgrind-step-") as tmp:
        source, marker = Path(tmp, "marker.c"), Path(tmp, "marker.so")
        source.write_text(_MARKER)
        subprocess.run(["cc", "-O1", "-shared", "-fPIC", str(source), "-o", str(marker)], check=True)
        out = Path(tmp, "callgrind.out")
        command = ["valgrind", "--tool=callgrind", "--collect-atstart=no",
                   f"--callgrind-out-file={out}", sys.executable, str(Path(__file__).resolve()),
                   "--fmu-dir", args.fmu_dir, "--marker", str(marker)] + (["--stubbed"] if args.stubbed else [])
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        subprocess.run(command, check=True, capture_output=True, env=env)
        short, long = _summary(Path(f"{out}.1")), _summary(Path(f"{out}.2"))
    print(f"{(long - short) / 400:.0f} instructions per base step "
          f"(0.1 s run: {short}, 0.3 s run: {long}){' (models stubbed)' if args.stubbed else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
