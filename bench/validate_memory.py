"""Peak RSS of ``rnfc-cosim validate`` on a large synthetic trace.

Writes a result and a reference CSV of ``--rows`` samples and ``--columns`` variables
(the result is the reference plus a small offset, so every variable passes), then runs
``python -m cosim.cli validate`` on them once per method in a child process and prints
the child's peak resident set size (``ru_maxrss``) next to the size of the files.

``--repo DIR`` (repeatable) runs the command from another checkout's sources
(``PYTHONPATH=DIR``), so two versions can be measured side by side in one run::

    python bench/validate_memory.py --rows 1000000 --columns 8 --repo . --repo ../main
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_traces(directory: Path, rows: int, columns: int) -> tuple[Path, Path]:
    time_s = np.linspace(0.0, 100.0, rows)
    names = [f"x{j}" for j in range(columns)]
    reference = np.column_stack([np.sin((j + 1) * 0.1 * time_s) for j in range(columns)])
    paths = []
    for label, values, prefix in (("reference", reference, ""), ("result", reference + 1e-12, "m.")):
        path = directory / f"{label}.csv"
        with open(path, "w", encoding="ascii") as stream:
            stream.write(",".join(['"time"'] + [f'"{prefix}{name}"' for name in names]) + "\n")
            for start in range(0, rows, 100_000):  # chunks: the benchmark itself stays small
                block = np.column_stack([time_s[start:start + 100_000], values[start:start + 100_000]])
                np.savetxt(stream, block, delimiter=",", fmt="%.17g")
        paths.append(path)
    return paths[1], paths[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--columns", type=int, default=8)
    parser.add_argument("--methods", nargs="+", default=["tolerance", "band", "tube"])
    parser.add_argument("--repo", action="append", default=[], help="checkout to run (repeatable)")
    args = parser.parse_args()
    repos = [Path(repo).resolve() for repo in (args.repo or ["."])]
    with tempfile.TemporaryDirectory(prefix="validate-memory-") as tmp:
        result, reference = write_traces(Path(tmp), args.rows, args.columns)
        size = (result.stat().st_size + reference.stat().st_size) / 2 ** 20
        print(f"{args.rows} rows x {args.columns} variables: two files of {size:.0f} MiB together")
        print(f"{'method':<10} {'checkout':<28} {'peak RSS (MiB)':>15} {'wall (s)':>9} exit")
        for method in args.methods:
            for repo in repos:
                env = {**os.environ, "PYTHONPATH": str(repo)}
                # a fresh grandchild per measurement: RUSAGE_CHILDREN keeps the maximum so far
                probe = [sys.executable, "-c",
                         "import resource, subprocess, sys; "
                         "status = subprocess.call(sys.argv[1:]); "
                         "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, status)",
                         sys.executable, "-m", "cosim.cli", "validate", str(result), str(reference),
                         "--method", method]
                start = time.perf_counter()
                # run from the checkout: `-m` puts the working directory first on sys.path
                out = subprocess.run(probe, env=env, cwd=repo, capture_output=True, text=True,
                                     check=True)
                wall = time.perf_counter() - start
                peak_kib, status = out.stdout.split()[-2:]
                print(f"{method:<10} {repo.name:<28} {int(peak_kib) / 1024:>15.0f} {wall:>9.1f} {status}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
