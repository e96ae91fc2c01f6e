"""Compare the numbers of two versions of the project: the paper loop and the reference cases.

Run each version's own interpreter on the same script, then compare the two dumps:

    python bench/compare_numbers.py dump new.npz                        # this checkout
    OTHER/.venv/bin/python bench/compare_numbers.py dump old.npz        # e.g. main, as a worktree
    python bench/compare_numbers.py diff old.npz new.npz

``dump`` imports ``fmu_src`` and ``cosim`` from the interpreter's installation, so the
dump belongs to whichever checkout that interpreter has installed (the path is printed).
It records

* the monolithic loop (``fmu_src.closed_loop.simulate_sampled``): the paper's 20 s at
  h = 0.5 ms for rho = 0.04, 0.08 and 0.12, Gauss-Seidel; 2 s with Jacobi; 2 s with the
  controller at twice the plant's step; 2 s with the adaptive plant integrator; 2 s with
  adaptation off; and 0.2 s of ``simulate_continuous``;
* every reference case of ``tests/reference`` regenerated in process
  (``cosim.traces.generators.generate_case``);
* co-simulations through freshly built FMUs and the master: the paper loop (20 s,
  Gauss-Seidel; 2 s, Jacobi) and every reference case re-simulated as
  ``tests/test_reference_traces.py`` does (player FMUs for the open-loop inputs).

``diff`` prints, per entry, the largest absolute difference and the largest difference
relative to the entry's largest magnitude, and the worst of all.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np


def _loop_entries() -> dict[str, np.ndarray]:
    from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_continuous, simulate_sampled
    from fmu_src.pendulum import StepperSettings
    from fmu_src.rnfc import RNFCParameters

    runs = {
        "gs_rho004_20s": (ClosedLoopSetup(), SamplingScheme(stop_time=20.0)),
        "gs_rho008_20s": (ClosedLoopSetup(controller=RNFCParameters(rho=0.08)), SamplingScheme(stop_time=20.0)),
        "gs_rho012_20s": (ClosedLoopSetup(controller=RNFCParameters(rho=0.12)), SamplingScheme(stop_time=20.0)),
        "jacobi_2s": (ClosedLoopSetup(), SamplingScheme(stop_time=2.0, coupling="jacobi")),
        "multirate_2s": (ClosedLoopSetup(controller=RNFCParameters(rho=0.12)),
                         SamplingScheme(stop_time=2.0, step_size=2.5e-4, controller_multiple=2)),
        "adaptive_plant_2s": (ClosedLoopSetup(stepper=StepperSettings(method="adaptive")),
                              SamplingScheme(stop_time=2.0)),
        "frozen_2s": (ClosedLoopSetup(controller=RNFCParameters(adaptation=False)), SamplingScheme(stop_time=2.0)),
        "narrow_basis_2s": (ClosedLoopSetup(controller=RNFCParameters(rho=0.12, mf_width=0.15, alpha=200.0,
                                                                       beta=200.0, gamma=1.0, mf_count=7)),
                            SamplingScheme(stop_time=2.0)),
    }
    entries = {}
    for name, (setup, scheme) in runs.items():
        trace = simulate_sampled(setup, scheme)
        for column, values in trace.columns().items():
            entries[f"monolithic/{name}/{column}"] = np.asarray(values)
        print(f"  monolithic {name}: {trace.time.size} samples, completed={trace.completed}")
    trace = simulate_continuous(ClosedLoopSetup(), stop_time=0.2, sample_interval=0.01)
    for column, values in trace.columns().items():
        entries[f"continuous/0.2s/{column}"] = np.asarray(values)
    return entries


def _reference_entries() -> dict[str, np.ndarray]:
    from cosim.traces.generators import CASE_NAMES, generate_case

    entries = {}
    for name in CASE_NAMES:
        case = generate_case(name)
        for j, column in enumerate(case.reference.names):
            entries[f"reference/{name}/{column}"] = np.asarray(case.reference.values[:, j])
        print(f"  reference case {name}: {case.reference.time.size} samples")
    return entries


def _cosim_entries(root: Path, work: Path) -> dict[str, np.ndarray]:
    import cosim
    from cosim.fmus.build import build_fmus
    from cosim.master.loading import system_from_dict
    from cosim.traces.crosscheck import case_paths, read_case
    from cosim.traces.generators import CASE_NAMES, PLAYER_MODEL, case_system_data

    sys.path.insert(0, str(root / "tests"))
    from trace_support import build_player

    fmus = build_fmus(work / "fmus", force=True)
    entries = {}
    paper = cosim.load_system(root / "experiments" / "paper.toml",
                              fmu_paths={"plant": fmus["PendulumPlant"], "controller": fmus["RNFCController"]})
    for name, system in (("paper_gs_20s", paper), ("paper_jacobi_2s", paper.replace(stop_time=2.0,
                                                                                     algorithm="jacobi"))):
        result = cosim.simulate(system)
        for column in result.columns:
            entries[f"cosim/{name}/{column}"] = np.asarray(result[column])
        print(f"  co-simulation {name}: completed={result.completed}")
    reference_dir = root / "tests" / "reference"
    for name in CASE_NAMES:
        case = read_case(reference_dir, name)
        settings = case.provenance.settings
        models = {entry["model"] for entry in settings["system"]["instances"].values()}
        paths = dict(fmus)
        if PLAYER_MODEL in models:
            paths[PLAYER_MODEL] = build_player(case_paths(reference_dir, name)["in"], work / f"player_{name}",
                                               tag=name)
        system = system_from_dict(case_system_data(settings, paths), base_dir=work, source=name)
        result = cosim.simulate(system)
        for column in result.columns:
            entries[f"cosim-case/{name}/{column}"] = np.asarray(result[column])
        print(f"  co-simulation of case {name}: completed={result.completed}")
    return entries


def dump(out: Path) -> None:
    import cosim
    import fmu_src

    root = Path(cosim.__file__).resolve().parent.parent
    print(f"dumping the numbers of {Path(fmu_src.__file__).resolve().parent}")
    entries = {}
    entries.update(_loop_entries())
    entries.update(_reference_entries())
    with tempfile.TemporaryDirectory(prefix="compare-numbers-") as tmp:
        entries.update(_cosim_entries(root, Path(tmp)))
    np.savez_compressed(out, **entries)
    print(f"{len(entries)} entries -> {out}")


def diff(old: Path, new: Path) -> float:
    a, b = np.load(old), np.load(new)
    missing = sorted(set(a.files) ^ set(b.files))
    if missing:
        print(f"entries in one dump only: {missing}")
    worst_abs = worst_rel = 0.0
    groups: dict[str, tuple[float, float, str]] = {}
    for name in sorted(set(a.files) & set(b.files)):
        x, y = a[name], b[name]
        if x.shape != y.shape:
            print(f"{name}: shapes differ, {x.shape} against {y.shape}")
            worst_abs = worst_rel = float("inf")
            continue
        absolute = float(np.max(np.abs(x - y))) if x.size else 0.0
        scale = float(np.max(np.abs(x))) if x.size else 0.0
        relative = absolute / scale if scale > 0.0 else absolute
        group = name.rsplit("/", 1)[0]
        best = groups.get(group, (0.0, 0.0, ""))
        if absolute >= best[0]:
            groups[group] = (absolute, relative, name.rsplit("/", 1)[1])
        worst_abs, worst_rel = max(worst_abs, absolute), max(worst_rel, relative)
    print("| run | largest absolute difference | relative to max abs | variable |")
    print("|---|---:|---:|---|")
    for group, (absolute, relative, variable) in groups.items():
        print(f"| {group} | {absolute:.3g} | {relative:.3g} | {variable} |")
    print(f"\nworst absolute difference {worst_abs:.3g}, worst relative {worst_rel:.3g} "
          f"over {len(set(a.files) & set(b.files))} entries")
    return worst_abs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    dump_parser = commands.add_parser("dump", help="record this installation's numbers")
    dump_parser.add_argument("out", type=Path)
    diff_parser = commands.add_parser("diff", help="compare two dumps")
    diff_parser.add_argument("old", type=Path)
    diff_parser.add_argument("new", type=Path)
    args = parser.parse_args(argv)
    if args.command == "dump":
        dump(args.out)
    else:
        diff(args.old, args.new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
