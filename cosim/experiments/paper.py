"""``rnfc-cosim paper``: the paper's experiment (section 6) through the co-simulation master.

The cases:

* ``rho``: the paper's three attenuation levels (0.04, 0.08, 0.12), plotted in Fig. 4-6;
* ``extra``: rho = 0.15, where the paper says the H-infinity tracking is "often poor";
* ``ablation`` (at rho = 0.04, against the rho = 0.04 run as the baseline): adaptation off,
  lambda = 0 (indirect control only) and 1 (direct only), a narrower membership width
  that conditions the fuzzy basis better, and the disturbance off.

Every case runs the two FMUs through :func:`cosim.simulate` (Gauss-Seidel, controller
then plant, as in ``experiments/paper.toml``).  The output folder receives the figures,
``summary.md``, ``summary.csv``, ``conditioning.csv``, one ``traces/<case>.npz`` per case
(every recorded column) and ``manifest.json`` (settings, versions, per-case provenance and
status).  Every file is written atomically; ``manifest.json`` says ``"status": "running"``
while the job runs, ``"partial"`` when a case did not complete and ``"interrupted"`` after
Ctrl-C (with the traces of the runs that had finished).
"""
from __future__ import annotations

import datetime
import io
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from ..master.errors import ParameterError, UsageError
from ..master.results import atomic_write_bytes, write_manifest
from ..master.description import SystemDescription
from ..master.model_info import parse_value
from .manifest import mark_failed
from .metrics import BasisConditioning, JointMetrics, basis_conditioning, joint_metrics
from .runner import (Case, CaseRun, CasesInterrupted, SettingsProblems, check_paper_config, ensure_fmus,
                     paper_system, run_cases, whole_multiple)

__all__ = ["PaperSettings", "PaperResult", "CaseSummary", "paper_cases", "validate_paper_settings",
           "check_paper_settings", "run_paper", "summarize_case", "write_traces", "read_trace"]

_log = logging.getLogger(__name__)


def _default_jobs() -> int:
    return 2 if (os.cpu_count() or 1) >= 2 else 1


@dataclass(frozen=True)
class PaperSettings:
    """What ``rnfc-cosim paper`` runs.

    Parameters
    ----------
    out_dir : Path
        Output folder (created).
    fmu_dir : Path
        Where the FMUs are built (only when missing or stale).
    config : Path or None
        System description; None: the project's ``paper.toml``.
    step_size : float
        Communication step h (s).
    stop_time : float
        End time (s); a whole number of steps.
    rhos : tuple of float
        The attenuation levels of the figures.
    extra_rhos : tuple of float
        Further levels in the summary only (the paper's "rho = 0.15" remark).
    ablation : bool
        Run the ablation cases.
    ablation_rho : float
        rho of the ablation cases; its rho run is the baseline (added if not in `rhos`).
    better_width : float
        mf_width of the better-conditioned ablation case (the span stays 0.4).
    settle_time : float
        Start (s) of the window of ``max |e|``; < stop_time.
    output_interval : float or None
        Recording interval (s), a multiple of h; None records every step.
    jobs : int
        Worker processes.
    """

    out_dir: Path = Path("results/paper")
    fmu_dir: Path = Path("build/fmus")
    config: Path | None = None
    step_size: float = 5e-4
    stop_time: float = 20.0
    rhos: tuple[float, ...] = (0.04, 0.08, 0.12)
    extra_rhos: tuple[float, ...] = (0.15,)
    ablation: bool = True
    ablation_rho: float = 0.04
    better_width: float = 0.2
    settle_time: float = 5.0
    output_interval: float | None = None
    jobs: int = field(default_factory=_default_jobs)


def validate_paper_settings(settings: PaperSettings) -> list[str]:
    """Every problem with `settings` (empty when they are usable)."""
    problems = SettingsProblems()
    positive = problems.positive

    if positive("step-size", settings.step_size) and positive("stop-time", settings.stop_time):
        if not whole_multiple(settings.stop_time, settings.step_size):
            problems.append(f"stop-time: {settings.stop_time!r} s is not a whole number of steps of "
                            f"{settings.step_size!r} s")
        if not (0 <= settings.settle_time < settings.stop_time):
            problems.append(f"settle-time: must be in [0, stop-time = {settings.stop_time!r}) s, "
                            f"got {settings.settle_time!r}")
        if settings.output_interval is not None and positive("output-interval", settings.output_interval):
            if not whole_multiple(settings.output_interval, settings.step_size):
                problems.append(f"output-interval: {settings.output_interval!r} s is not a multiple of "
                                f"the step size {settings.step_size!r} s")
    if not settings.rhos:
        problems.append("rho: give at least one attenuation level")
    for rho in (*settings.rhos, *settings.extra_rhos, settings.ablation_rho):
        positive("rho", rho)
    if len(set(settings.rhos) | set(settings.extra_rhos)) != len(settings.rhos) + len(settings.extra_rhos):
        problems.append("rho: each attenuation level may appear once (in --rho and --extra-rho together)")
    positive("better-width", settings.better_width)
    problems.worker_count(settings.jobs)
    return list(problems)


def check_paper_settings(settings: PaperSettings) -> None:
    """Raise :class:`~cosim.master.errors.UsageError` with every problem of `settings`."""
    problems = validate_paper_settings(settings)
    if problems:
        raise UsageError("; ".join(problems))


def _rho_case(rho: float, group: str) -> Case:
    return Case(name=f"rho_{rho:g}", label=f"rho = {rho:g}", group=group,
                parameters=(("controller.rho", float(rho)),))


def paper_cases(settings: PaperSettings) -> tuple[Case, ...]:
    """The cases of `settings`, figures' cases first, then extra levels, then the ablation."""
    cases = [_rho_case(rho, "rho") for rho in settings.rhos]
    cases += [_rho_case(rho, "extra") for rho in settings.extra_rhos]
    if settings.ablation:
        rho = float(settings.ablation_rho)
        if rho not in (*settings.rhos, *settings.extra_rhos):
            cases.append(_rho_case(rho, "ablation"))
        base = (("controller.rho", rho),)
        width = float(settings.better_width)
        cases += [
            Case(f"adaptation_off_rho_{rho:g}", f"adaptation off (rho = {rho:g})", "ablation",
                 base + (("controller.adaptation", False),)),
            Case(f"lambda_0_rho_{rho:g}", f"lambda = 0, indirect only (rho = {rho:g})", "ablation",
                 base + (("controller.lambda", 0.0),)),
            Case(f"lambda_1_rho_{rho:g}", f"lambda = 1, direct only (rho = {rho:g})", "ablation",
                 base + (("controller.lambda", 1.0),)),
            Case(f"mf_width_{width:g}_rho_{rho:g}", f"mf_width = {width:g} (rho = {rho:g})", "ablation",
                 base + (("controller.mf_width", width),)),
            Case(f"disturbance_off_rho_{rho:g}", f"disturbance off (rho = {rho:g})", "ablation",
                 base + (("plant.disturbance", False),)),
        ]
    return tuple(cases)


@dataclass(frozen=True)
class CaseSummary:
    """The numbers of one case.

    Attributes
    ----------
    run : CaseRun
    parameters : dict
        The controller/plant values that define the case (rho, lambda, adaptation,
        mf_count, mf_span, mf_width, disturbance), from the run's configuration.
    joints : tuple of JointMetrics
        Joint 1 and joint 2.
    ise_at_settle : tuple of float
        ``ise_i`` at the settle time (rad^2 s), so that ``ise - ise_at_settle`` is the
        part accumulated after the initial transient.
    conditioning : BasisConditioning or None
        Only for the ablation's baseline and the better-width case.
    """

    run: CaseRun
    parameters: dict
    joints: tuple[JointMetrics, ...]
    ise_at_settle: tuple[float, ...]
    conditioning: BasisConditioning | None = None


_CASE_PARAMETERS = (("rho", "controller.rho", float), ("lambda", "controller.lambda", float),
                    ("adaptation", "controller.adaptation", bool), ("mf_count", "controller.mf_count", int),
                    ("mf_span", "controller.mf_span", float), ("mf_width", "controller.mf_width", float),
                    ("disturbance", "plant.disturbance", bool))


def _case_parameters(run: CaseRun, system: SystemDescription) -> dict:
    """Effective values of the parameters that tell the cases apart.

    The run's configured start values, else the FMU's start values from its modelDescription.
    """
    instances = run.manifest["configuration"]["instances"]
    values = {}
    for key, qualified_name, kind in _CASE_PARAMETERS:
        instance, variable = qualified_name.split(".", 1)
        configured = instances[instance]["parameters"]
        if variable in configured:
            values[key] = kind(configured[variable])
        else:
            start = system.variable(qualified_name).start
            values[key] = parse_value(start, system.variable(qualified_name).type)
    return values


def summarize_case(run: CaseRun, system: SystemDescription, *, settle_time: float,
                   conditioning: bool = False) -> CaseSummary:
    """The summary numbers of one run (see :mod:`cosim.experiments.metrics`).

    Parameters
    ----------
    run : CaseRun
    system : SystemDescription
        The base set-up the case ran on (step size, the controller's step multiple and
        the FMUs' start values).
    settle_time : float
        Start (s) of the ``max |e|`` window.
    conditioning : bool
        Also compute the fuzzy basis conditioning along the run's trajectory.
    """
    controller_step = system.step_size * system.instance("controller").step_multiple
    data = run.data
    joints = tuple(joint_metrics(data, joint=j, controller_step=controller_step, settle_time=settle_time)
                   for j in (1, 2))
    at_settle = []
    for j in (1, 2):
        ise = np.asarray(data[f"controller.ise{j}"]) if len(data) else np.zeros(0)
        before = np.asarray(data["time"]) <= settle_time + 1e-9 * max(1.0, settle_time)
        at_settle.append(float(ise[before][-1]) if before.any() else float("nan"))
    parameters = _case_parameters(run, system)
    cond = None
    if conditioning and len(data):
        states = np.column_stack([data[f"plant.{name}"] for name in ("q1", "dq1", "q2", "dq2")])
        cond = basis_conditioning(states, mf_count=parameters["mf_count"], mf_span=parameters["mf_span"],
                                  mf_width=parameters["mf_width"])
    return CaseSummary(run=run, parameters=parameters, joints=joints, ise_at_settle=tuple(at_settle),
                       conditioning=cond)


@dataclass(frozen=True)
class PaperResult:
    """What :func:`run_paper` produced.

    Attributes
    ----------
    settings : PaperSettings
    summaries : tuple of CaseSummary
        In the order of :func:`paper_cases`.
    files : dict
        ``{role: Path}`` of the files written.
    wall_time : float
        Seconds for the whole job (FMU build check, runs, figures, files).
    completed : bool
        Every case reached its stop time.
    interrupted : bool
        Ctrl-C stopped the job; `summaries` holds the runs that had finished.
    """

    settings: PaperSettings
    summaries: tuple[CaseSummary, ...]
    files: dict
    wall_time: float
    completed: bool
    interrupted: bool = False


def write_traces(path: Path, data: np.ndarray) -> None:
    """Write one run's columns to a compressed ``.npz`` (one array per column), atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{name: np.asarray(data[name]) for name in data.dtype.names})
    atomic_write_bytes(path, buffer.getvalue())


def read_trace(path: Path) -> np.ndarray:
    """Read a ``.npz`` written by :func:`write_traces` back into a structured array."""
    with np.load(path) as archive:
        names = list(archive.files)
        if "time" in names:
            names.remove("time")
            names.insert(0, "time")
        columns = {name: archive[name] for name in names}
    out = np.empty(len(columns["time"]), dtype=[(name, np.float64) for name in names])
    for name, values in columns.items():
        out[name] = values
    return out


def _settings_dict(settings: PaperSettings) -> dict:
    return {key: (str(value) if isinstance(value, Path) else value) for key, value in asdict(settings).items()}


def run_paper(settings: PaperSettings = PaperSettings(), *, progress: bool | None = None,
              command: Sequence[str] | None = None) -> PaperResult:
    """Build the FMUs if needed, co-simulate every case and write figures and summary.

    The order: the settings and the system description are checked, the FMUs are built
    when missing or stale, the system is validated against them; only then is the output
    folder written (``manifest.json`` first, ``"status": "running"``).

    Parameters
    ----------
    settings : PaperSettings
    progress : bool or None
        Progress bar over the cases on stderr (None: when stderr is a terminal).
    command : sequence of str, optional
        The command line, recorded in manifest.json.

    Returns
    -------
    PaperResult
        ``interrupted`` is True after Ctrl-C: the traces of the runs that had finished and
        ``manifest.json`` (``"status": "interrupted"``) are written, the figures and the
        summary are not.

    Raises
    ------
    UsageError
        For unusable settings (nothing is run).
    ConfigError
        For a missing or broken system description (nothing is run or written).
    """
    check_paper_settings(settings)
    config_path = check_paper_config(settings.config)
    started = time.perf_counter()
    started_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    fmu_paths = ensure_fmus(settings.fmu_dir)
    system = paper_system(fmu_paths, config=settings.config, step_size=settings.step_size,
                          stop_time=settings.stop_time, output_interval=settings.output_interval)
    cases = paper_cases(settings)
    for case in cases:  # every case's start values are checked before the first file is written
        system.with_parameters(dict(case.parameters), key=f"case {case.name}")

    out = Path(settings.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    header = {"command": list(command) if command is not None else None, "rnfc_cosim": __version__,
              "started_at": started_at, "settings": _settings_dict(settings),
              "config": str(Path(config_path).resolve()),
              "fmus": {name: str(path) for name, path in fmu_paths.items()}}
    write_manifest(manifest_path, {**header, "status": "running", "completed": False, "partial": True})
    try:
        return _cases_and_files(settings, system, cases, out, header, started, command, progress)
    except ParameterError:
        raise  # the manifest is gone already: a refused configuration wrote nothing
    except Exception as exc:
        mark_failed(manifest_path, header, started, exc)
        raise


def _cases_and_files(settings, system, cases, out, header, started, command, progress) -> PaperResult:
    """The cases and their files, once the system is valid and the output folder holds a running manifest."""
    from . import figures, summary

    manifest_path = out / "manifest.json"
    files: dict[str, Path] = {}
    try:
        runs = run_cases(system, cases, jobs=settings.jobs, progress=progress, description="paper")
    except ParameterError:
        # an FMU refused a case's parameters: a bad configuration (exit 2), not a run, so
        # no manifest is left saying "running" (nothing else was written yet)
        manifest_path.unlink(missing_ok=True)
        raise
    except CasesInterrupted as interrupt:
        for run in interrupt.finished:
            files[f"trace:{run.case.name}"] = _write_case_trace(out, run)
        wall_time = time.perf_counter() - started
        write_manifest(manifest_path, {
            **header, "status": "interrupted", "completed": False, "partial": True, "interrupted": True,
            "wall_time_s": wall_time,
            "files": {role: str(path.relative_to(out)) for role, path in files.items()},
            "cases": [{"name": case.name, "label": case.label, "group": case.group,
                       "parameters": dict(case.parameters),
                       "status": _case_status(next((r for r in interrupt.finished if r.case == case), None))}
                      for case in cases],
        })
        files["manifest"] = manifest_path
        summaries = tuple(summarize_case(run, system, settle_time=settings.settle_time)
                          for run in interrupt.finished)
        return PaperResult(settings=settings, summaries=summaries, files=files, wall_time=wall_time,
                           completed=False, interrupted=True)

    width = float(settings.better_width)
    conditioning_cases = {f"rho_{settings.ablation_rho:g}", f"mf_width_{width:g}_rho_{settings.ablation_rho:g}"}
    summaries = tuple(summarize_case(run, system, settle_time=settings.settle_time,
                                     conditioning=settings.ablation and run.completed
                                     and run.case.name in conditioning_cases)
                      for run in runs)
    for run in runs:
        files[f"trace:{run.case.name}"] = _write_case_trace(out, run)
    figure_runs = [s.run for s in summaries if s.run.case.group == "rho"]
    files["fig4"] = figures.tracking_figure(figure_runs, joint=1, path=out / "fig4_q1.png")
    files["fig5"] = figures.tracking_figure(figure_runs, joint=2, path=out / "fig5_q2.png")
    files["fig6"] = figures.ise_figure(figure_runs, path=out / "fig6_ise.png")
    files["summary_csv"] = summary.write_summary_csv(out / "summary.csv", summaries,
                                                     settle_time=settings.settle_time)
    files["conditioning_csv"] = summary.write_conditioning_csv(out / "conditioning.csv", summaries)
    completed = all(run.completed for run in runs)
    wall_time = time.perf_counter() - started
    files["summary_md"] = summary.write_summary_md(out / "summary.md", summaries, settings=settings,
                                                   wall_time=wall_time, command=command)
    wall_time = time.perf_counter() - started
    write_manifest(manifest_path, {
        **header, "status": "completed" if completed else "partial", "completed": completed,
        "partial": not completed, "interrupted": False, "wall_time_s": wall_time,
        "files": {role: str(path.relative_to(out)) for role, path in files.items()},
        "cases": [{"name": s.run.case.name, "label": s.run.case.label, "group": s.run.case.group,
                   "parameters": dict(s.run.case.parameters), "status": _case_status(s.run),
                   "completed": s.run.completed, "error": s.run.error, "wall_time_s": s.run.wall_time,
                   "run": s.run.manifest}
                  for s in summaries],
    })
    files["manifest"] = manifest_path
    return PaperResult(settings=settings, summaries=summaries, files=files, wall_time=wall_time,
                       completed=completed)


def _write_case_trace(out: Path, run: CaseRun) -> Path:
    path = out / "traces" / f"{run.case.name}.npz"
    write_traces(path, run.data)
    return path


def _case_status(run: CaseRun | None) -> str:
    """``completed``, ``failed`` or ``not run`` (interrupted before it came back)."""
    if run is None:
        return "not run"
    return "completed" if run.completed else "failed"
