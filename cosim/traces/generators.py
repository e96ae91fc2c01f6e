"""Reference traces generated from the independent paths in :mod:`fmu_src` (no FMI).

``rnfc-cosim reference [--out tests/reference]`` writes every case of
:data:`CASES` in the FMI cross-check layout (:mod:`cosim.crosscheck`):
``{Case}_ref.csv``, ``{Case}_in.csv`` for cases with inputs, ``{Case}_ref.opt``
and the provenance sidecar ``{Case}_ref.json``.

Cases (all times in s):

``PlantChirp``, ``PlantChirpDisturbed``
    The plant alone under a chirp-like force input, disturbance off and on,
    computed with :class:`fmu_src.pendulum.PendulumStepper` (RK4 with the FMU's
    default ``max_substep``), the input held over each communication step:
    the same discretisation as the FMU, so an FMU result must agree to
    rounding error.
``PlantChirpExact``, ``PlantChirpDisturbedExact``
    The same experiments integrated by ``solve_ivp`` (DOP853, rtol 1e-10,
    atol 1e-12), restarted at every communication step with the input held:
    the exact solution of the sampled-input problem, to check the FMU's
    integration error (1e-6 absolute).
``ControllerOpenLoop``
    The controller alone, fed a recorded state trajectory (a closed-loop run
    with a *different* design, rho = 0.08, so that the controller's outputs
    do not feed back into its inputs), computed with
    :class:`fmu_src.rnfc.RNFCController` stepped in process.
``ClosedLoopRho004``, ``ClosedLoopRho008``, ``ClosedLoopRho012``
    The paper's closed loop (``experiments/paper.toml``: Gauss-Seidel,
    controller then plant, h = 0.5 ms, 20 s) for rho = 0.04, 0.08, 0.12, from
    :func:`fmu_src.closed_loop.simulate_sampled`.

The plant cases start hanging down, x0 = [pi, 0, 0, 0], the stable
equilibrium: upright, the uncontrolled pendulum falls over in well under a
second, so a chirp could not be followed for long there.

Each case's provenance settings hold the co-simulation that re-creates it
(``settings["system"]``: experiment, instances with their FMU model names and
start values, connections) and how to validate the result
(``settings["validation"]``).  The generator derives the fmu_src objects from
those very start values, so the trace and the system that must reproduce it
cannot disagree.  :func:`case_system_data` turns the settings into input for
:func:`cosim.master.loading.system_from_dict`.

Inputs (``_in.csv``) hold the input signal at every communication point
``t_k = t0 + k h``; the value at ``t_k`` is held over ``[t_k, t_k + h]``.  A
player that outputs the ``_in.csv`` value at its current time, coupled by
Jacobi, delivers exactly that.
"""
from __future__ import annotations

import logging
import math
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.integrate import solve_ivp

from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_sampled
from fmu_src.pendulum import STATE_NAMES, PendulumModel, PendulumParameters, PendulumStepper, StepperSettings
from fmu_src.reference import ReferenceTrajectory
from fmu_src.rnfc import RNFCController, RNFCParameters

from .crosscheck import CrossCheckCase, ExperimentOptions, Provenance, Trace, write_case
from ..master.errors import ConfigError

__all__ = [
    "ChirpInput",
    "CaseDefinition",
    "CASES",
    "CASE_NAMES",
    "PLAYER_MODEL",
    "PAPER_EXPERIMENT",
    "PAPER_PLANT_PARAMETERS",
    "PAPER_CONTROLLER_PARAMETERS",
    "case_definition",
    "case_system",
    "generate_case",
    "generate_references",
    "case_system_data",
    "plant_parameters_from_fmu",
    "controller_parameters_from_fmu",
]

_log = logging.getLogger(__name__)

#: model name that stands for "a player FMU of this case's _in.csv" in ``settings["system"]``
PLAYER_MODEL = "player"

PLANT_MODEL, CONTROLLER_MODEL = "PendulumPlant", "RNFCController"

#: plant outputs (modelDescription names)
PLANT_OUTPUTS = STATE_NAMES + ("energy",)

#: controller outputs (modelDescription names), in the adapter's order
CONTROLLER_OUTPUTS = ("u1", "u2", "qd1", "qd2", "e1", "e2", "ise1", "ise2", "ur1", "ur2",
                      "phi_norm", "theta_norm", "w_norm", "g_hat_margin")

#: the experiment of experiments/paper.toml (checked against the file by the tests)
PAPER_EXPERIMENT = {"start_time": 0.0, "stop_time": 20.0, "step_size": 5e-4,
                    "algorithm": "gauss-seidel", "order": ["controller", "plant"]}

#: the plant start values of experiments/paper.toml
PAPER_PLANT_PARAMETERS = {"m0": 1.0, "m1": 0.5, "l": 0.5, "g": 9.81, "q1_0": 0.2, "dq1_0": 0.0,
                          "q2_0": 0.2, "dq2_0": 0.0, "disturbance": True}

#: the controller start values of experiments/paper.toml (rho set per case)
PAPER_CONTROLLER_PARAMETERS = {"rho": 0.04, "q_weight": 10.0, "alpha": 1.0, "gamma": 0.01,
                               "alpha1": 2.0, "alpha2": 1.0, "mf_count": 5, "mf_span": 0.4,
                               "mf_width": 1.0}

#: the paper's feedback: all four states to the controller, the forces to the plant
PAPER_CONNECTIONS = tuple([{"from": f"plant.{name}", "to": f"controller.{name}"} for name in STATE_NAMES]
                          + [{"from": f"controller.u{i}", "to": f"plant.u{i}"} for i in (1, 2)])

#: the command that regenerates the checked-in traces
COMMAND = "rnfc-cosim reference --out tests/reference"

#: tolerances of the exact (solve_ivp) plant references
EXACT_RTOL, EXACT_ATOL = 1e-10, 1e-12

#: what a same-discretisation result must meet (FMU against fmu_src): the validator's default
TIGHT = {"method": "tolerance", "rtol": 1e-6, "atol": 1e-9}
#: what the plant FMU must meet against the exact solution
EXACT = {"method": "tolerance", "rtol": 0.0, "atol": 1e-6}


# ------------------------------------------------------------------------------ inputs

@dataclass(frozen=True)
class ChirpInput:
    """Two linear chirps, one per force input.

    ``u_i(t) = amplitude_i sin(2 pi (f0_i (t - t0) + (f1_i - f0_i) (t - t0)^2 / (2 T)))``:
    the instantaneous frequency sweeps linearly from ``f0_i`` at ``t0`` to
    ``f1_i`` at ``t0 + T``.

    Parameters
    ----------
    amplitude : tuple of 2 float
        Force amplitudes (N).
    start_frequency, stop_frequency : tuple of 2 float
        ``f0_i``, ``f1_i`` (Hz), >= 0.
    duration : float
        Sweep time T (s), > 0.
    start_time : float
        t0 (s).
    """

    amplitude: tuple[float, float] = (1.5, 1.0)
    start_frequency: tuple[float, float] = (0.1, 1.5)
    stop_frequency: tuple[float, float] = (2.0, 0.2)
    duration: float = 5.0
    start_time: float = 0.0

    def __post_init__(self):
        for name in ("amplitude", "start_frequency", "stop_frequency"):
            value = getattr(self, name)
            if len(value) != 2 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"{name}: must be 2 finite values, got {value!r}")
        if min(self.start_frequency + self.stop_frequency) < 0:
            raise ValueError("start_frequency, stop_frequency: must be >= 0 Hz")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration: must be a finite positive time, got {self.duration!r}")

    def evaluate(self, t) -> np.ndarray:
        """The forces at the times ``t`` (s, shape (k,)) -> shape (k, 2) (N)."""
        tau = np.asarray(t, dtype=float).reshape(-1, 1) - self.start_time
        f0, f1 = np.asarray(self.start_frequency), np.asarray(self.stop_frequency)
        phase = 2.0 * np.pi * (f0 * tau + (f1 - f0) * tau ** 2 / (2.0 * self.duration))
        return np.asarray(self.amplitude) * np.sin(phase)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe settings."""
        return {"amplitude": list(self.amplitude), "start_frequency": list(self.start_frequency),
                "stop_frequency": list(self.stop_frequency), "duration": self.duration,
                "start_time": self.start_time}


# ------------------------------------------------------------------------------ cases

@dataclass(frozen=True)
class CaseDefinition:
    """One reference case.

    Parameters
    ----------
    name : str
        ``{Case}`` of the file names.
    kind : {"plant-sampled", "plant-exact", "controller", "closed-loop"}
        Which generator makes it (module docstring).
    description : str
        One line for the provenance and the listing.
    disturbance : bool
        Plant cases: the paper's disturbance d(qd, t) on.
    rho : float
        Closed-loop cases: the controller's attenuation level.
    """

    name: str
    kind: str
    description: str
    disturbance: bool = False
    rho: float = 0.04


KINDS = ("plant-sampled", "plant-exact", "controller", "closed-loop")

CASES: tuple[CaseDefinition, ...] = (
    CaseDefinition("PlantChirp", "plant-sampled",
                   "plant open loop under a chirp, disturbance off; fmu_src RK4 (same discretisation)"),
    CaseDefinition("PlantChirpDisturbed", "plant-sampled",
                   "plant open loop under a chirp, disturbance on; fmu_src RK4 (same discretisation)",
                   disturbance=True),
    CaseDefinition("PlantChirpExact", "plant-exact",
                   "plant open loop under a chirp, disturbance off; solve_ivp rtol 1e-10, input held"),
    CaseDefinition("PlantChirpDisturbedExact", "plant-exact",
                   "plant open loop under a chirp, disturbance on; solve_ivp rtol 1e-10, input held",
                   disturbance=True),
    CaseDefinition("ControllerOpenLoop", "controller",
                   "controller (rho 0.04) open loop fed the states of a rho = 0.08 closed-loop run"),
    CaseDefinition("ClosedLoopRho004", "closed-loop", "paper closed loop, rho = 0.04", rho=0.04),
    CaseDefinition("ClosedLoopRho008", "closed-loop", "paper closed loop, rho = 0.08", rho=0.08),
    CaseDefinition("ClosedLoopRho012", "closed-loop", "paper closed loop, rho = 0.12", rho=0.12),
)

CASE_NAMES = tuple(case.name for case in CASES)


def case_definition(name: str) -> CaseDefinition:
    """The case called ``name``; ConfigError naming the known cases otherwise."""
    for case in CASES:
        if case.name == name:
            return case
    raise ConfigError(f"unknown reference case '{name}'; cases are {', '.join(CASE_NAMES)}")


# plant open loop: 5 s of chirp at h = 2 ms, so that each step takes two RK4 substeps
_PLANT_CHIRP = ChirpInput()
_PLANT_STEP = 2e-3
_PLANT_STOP = 5.0
_PLANT_X0 = {"q1_0": math.pi, "dq1_0": 0.0, "q2_0": 0.0, "dq2_0": 0.0}
#: the hanging pendulum swings well past pi/2, the FMU's default divergence limit; the
#: disturbed one also goes over the top
_PLANT_DIVERGENCE_LIMIT = 100.0
#: max_substep the plant FMU uses against the exact reference of the disturbed case: at the
#: default 1 ms, RK4 is 3.8e-6 off the exact solution there (fast swings over the top); at
#: 0.25 ms 1.4e-8 (fourth order).  The undisturbed case passes at the default.
_DISTURBED_EXACT_MAX_SUBSTEP = 2.5e-4

# controller open loop: 4 s at h = 1 ms, recorded every 2 ms; the states come from a closed
# loop at 0.5 ms (stable there, unlike at 1 ms), taken every other step
_CONTROLLER_STEP = 1e-3
_CONTROLLER_STOP = 4.0
_CONTROLLER_RECORD_EVERY = 2
_SOURCE_RHO = 0.08
_SOURCE_STEP = 5e-4

#: closed loop: record every 20 base steps (10 ms), which keeps each file under 1 MB
_CLOSED_LOOP_RECORD_EVERY = 20


def plant_parameters_from_fmu(values: Mapping[str, Any]) -> tuple[PendulumParameters, tuple[float, ...],
                                                                     StepperSettings]:
    """The fmu_src plant that PendulumPlant builds from these start values.

    Parameters
    ----------
    values : mapping
        PendulumPlant start values by FMI name (``m1``, ``q1_0``, ``max_substep``, ...);
        missing ones take the FMU's defaults.

    Returns
    -------
    (PendulumParameters, initial state (4,), StepperSettings)
    """
    defaults_p, defaults_s = PendulumParameters(), StepperSettings()
    params = PendulumParameters(
        m0=float(values.get("m0", defaults_p.m0)), m1=float(values.get("m1", defaults_p.m1)),
        l=float(values.get("l", defaults_p.l)), g=float(values.get("g", defaults_p.g)),
        disturbance=bool(values.get("disturbance", defaults_p.disturbance)),
        disturbance_scale=float(values.get("disturbance_scale", defaults_p.disturbance_scale)))
    integrator = int(values.get("integrator", 0))
    if integrator != 0:
        raise ValueError("integrator: the reference generator models the RK4 plant (integrator = 0)")
    settings = StepperSettings(max_substep=float(values.get("max_substep", defaults_s.max_substep)))
    x0 = tuple(float(values.get(f"{name}_0", default))
               for name, default in zip(STATE_NAMES, (0.2, 0.0, 0.2, 0.0)))
    return params, x0, settings


_CONTROLLER_FIELD = {"lambda": "lam"}


def controller_parameters_from_fmu(values: Mapping[str, Any]) -> RNFCParameters:
    """The RNFCParameters that RNFCController builds from these start values.

    Only design parameters are accepted (the reference generators use the paper's
    reference trajectory, the FMU's default); ``r_weight`` = 0 means None.
    """
    names = {f.name for f in RNFCParameters.__dataclass_fields__.values()}
    fields = {}
    for fmi_name, value in values.items():
        name = _CONTROLLER_FIELD.get(fmi_name, fmi_name)
        if name not in names:
            raise ValueError(f"{fmi_name}: not a design parameter the reference generator models")
        fields[name] = value
    if fields.get("r_weight") == 0:
        fields["r_weight"] = None
    return RNFCParameters(**fields)


def _time_grid(start: float, stop: float, step: float) -> np.ndarray:
    """t_k = t0 + k h, k = 0..n, exactly as the master computes them."""
    n = int(round((stop - start) / step))
    return start + np.arange(n + 1) * step


def _plant_system(case: CaseDefinition, *, exact: bool) -> dict[str, Any]:
    plant = {"m0": 1.0, "m1": 0.5, "l": 0.5, "g": 9.81, **_PLANT_X0,
             "disturbance": case.disturbance, "divergence_limit": _PLANT_DIVERGENCE_LIMIT}
    if exact and case.disturbance:
        plant["max_substep"] = _DISTURBED_EXACT_MAX_SUBSTEP
    return {
        "experiment": {"start_time": 0.0, "stop_time": _PLANT_STOP, "step_size": _PLANT_STEP,
                       "output_interval": _PLANT_STEP, "algorithm": "jacobi"},
        "instances": {"player": {"model": PLAYER_MODEL, "parameters": {}},
                      "plant": {"model": PLANT_MODEL, "parameters": plant}},
        "connections": [{"from": f"player.u{i}", "to": f"plant.u{i}"} for i in (1, 2)],
    }


def _plant_case(case: CaseDefinition, *, exact: bool) -> tuple[Trace, Trace, dict[str, Any]]:
    system = _plant_system(case, exact=exact)
    params, x0, stepper_settings = plant_parameters_from_fmu(system["instances"]["plant"]["parameters"])
    experiment = system["experiment"]
    times = _time_grid(experiment["start_time"], experiment["stop_time"], experiment["step_size"])
    forces = _PLANT_CHIRP.evaluate(times)
    model = PendulumModel(params)
    states = np.empty((times.size, 4))
    states[0] = x0
    if exact:
        x = np.array(x0, dtype=float)
        for k in range(times.size - 1):
            u = forces[k].copy()
            solution = solve_ivp(lambda t, y: model.rhs(t, y, u), (times[k], times[k + 1]), x,
                                 method="DOP853", rtol=EXACT_RTOL, atol=EXACT_ATOL)
            if not solution.success:
                raise RuntimeError(f"{case.name}: solve_ivp failed at t = {times[k]!r} s: "
                                   f"{solution.message}")
            x = solution.y[:, -1].copy()
            states[k + 1] = x
        generator = (f"scipy.integrate.solve_ivp (DOP853, rtol={EXACT_RTOL!r}, atol={EXACT_ATOL!r}) "
                     "restarted at every communication step, input held")
    else:
        stepper = PendulumStepper(model, np.array(x0, dtype=float), t0=float(times[0]),
                                  settings=stepper_settings)
        h = experiment["step_size"]
        for k in range(times.size - 1):
            stepper.step((float(forces[k, 0]), float(forces[k, 1])), h, t=float(times[k]))
            states[k + 1] = stepper.x
        generator = (f"fmu_src.pendulum.PendulumStepper (rk4, max_substep="
                     f"{stepper_settings.max_substep!r}), input held per step")
    energy = np.array([model.energy(x) for x in states])
    reference = Trace.from_columns(times, {**{name: states[:, j] for j, name in enumerate(STATE_NAMES)},
                                           "energy": energy})
    inputs = Trace.from_columns(times, {"u1": forces[:, 0], "u2": forces[:, 1]})
    settings = {"generator": generator, "chirp": _PLANT_CHIRP.to_dict(), "system": system,
                "validation": {**(EXACT if exact else TIGHT), "prefix": "plant"}}
    return reference, inputs, settings


def _controller_outputs(out, ise, diagnostics) -> list[float]:
    """The RNFCController FMU's outputs, in :data:`CONTROLLER_OUTPUTS` order."""
    return [float(out.u[0]), float(out.u[1]), float(out.yd[0]), float(out.yd[1]),
            float(out.error[0]), float(out.error[2]), float(ise[0]), float(ise[1]),
            float(out.robust_term[0]), float(out.robust_term[1]),
            diagnostics["phi_norm"], diagnostics["theta_norm"], diagnostics["w_norm"],
            diagnostics["g_hat_margin"]]


def _controller_system() -> dict[str, Any]:
    return {
        "experiment": {"start_time": 0.0, "stop_time": _CONTROLLER_STOP, "step_size": _CONTROLLER_STEP,
                       "output_interval": _CONTROLLER_RECORD_EVERY * _CONTROLLER_STEP,
                       "algorithm": "jacobi"},
        "instances": {"player": {"model": PLAYER_MODEL, "parameters": {}},
                      "controller": {"model": CONTROLLER_MODEL,
                                     "parameters": dict(PAPER_CONTROLLER_PARAMETERS)}},
        "connections": [{"from": f"player.{name}", "to": f"controller.{name}"} for name in STATE_NAMES],
    }


def _controller_case(case: CaseDefinition) -> tuple[Trace, Trace, dict[str, Any]]:
    # the recorded states: the paper's closed loop with another design
    source_plant = dict(PAPER_PLANT_PARAMETERS)
    source_controller = {**PAPER_CONTROLLER_PARAMETERS, "rho": _SOURCE_RHO}
    plant_params, x0, stepper_settings = plant_parameters_from_fmu(source_plant)
    setup = ClosedLoopSetup(plant=plant_params, controller=controller_parameters_from_fmu(source_controller),
                            initial_state=x0, stepper=stepper_settings)
    every = int(round(_CONTROLLER_STEP / _SOURCE_STEP))
    source = simulate_sampled(setup, SamplingScheme(
        step_size=_SOURCE_STEP, stop_time=_CONTROLLER_STOP, coupling=PAPER_EXPERIMENT["algorithm"],
        order=tuple(PAPER_EXPERIMENT["order"]), record_every=every))
    if not source.completed:
        raise RuntimeError(f"{case.name}: the source closed loop failed: {source.message}")
    times = _time_grid(0.0, _CONTROLLER_STOP, _CONTROLLER_STEP)
    if times.size != source.time.size or np.max(np.abs(times - source.time)) > 1e-12:
        raise RuntimeError(f"{case.name}: source samples do not fall on the controller's steps")
    states = source.state

    system = _controller_system()
    controller_values = system["instances"]["controller"]["parameters"]
    controller = RNFCController(controller_parameters_from_fmu(controller_values),
                                reference=ReferenceTrajectory.paper())
    rows = [_controller_outputs(controller.control(times[0], states[0]), (0.0, 0.0),
                                controller.diagnostics(x=states[0]))]
    h = _CONTROLLER_STEP
    for k in range(times.size - 1):
        out = controller.step(float(times[k]), h, states[k])
        if (k + 1) % _CONTROLLER_RECORD_EVERY == 0:
            rows.append(_controller_outputs(out, controller.ise, controller.diagnostics()))
    recorded = times[::_CONTROLLER_RECORD_EVERY]
    reference = Trace(time=recorded, names=CONTROLLER_OUTPUTS, values=np.array(rows))
    inputs = Trace(time=times, names=STATE_NAMES, values=states)
    settings = {
        "generator": "fmu_src.rnfc.RNFCController stepped in process (step(t_k, h, x_k)); row at t0 "
                     "is the init-mode preview control(t0, x0) with ise = 0",
        "state_source": {"generator": "fmu_src.closed_loop.simulate_sampled",
                         "plant": source_plant, "controller": source_controller,
                         "step_size": _SOURCE_STEP, "coupling": PAPER_EXPERIMENT["algorithm"],
                         "order": PAPER_EXPERIMENT["order"], "taken_every": every},
        "system": system,
        "validation": {**TIGHT, "prefix": "controller"},
    }
    return reference, inputs, settings


def _closed_loop_system(rho: float) -> dict[str, Any]:
    return {
        "experiment": {**PAPER_EXPERIMENT,
                       "output_interval": _CLOSED_LOOP_RECORD_EVERY * PAPER_EXPERIMENT["step_size"]},
        "instances": {"plant": {"model": PLANT_MODEL, "parameters": dict(PAPER_PLANT_PARAMETERS)},
                      "controller": {"model": CONTROLLER_MODEL,
                                     "parameters": {**PAPER_CONTROLLER_PARAMETERS, "rho": rho}}},
        "connections": [dict(c) for c in PAPER_CONNECTIONS],
    }


def _closed_loop_case(case: CaseDefinition) -> tuple[Trace, None, dict[str, Any]]:
    system = _closed_loop_system(case.rho)
    experiment = system["experiment"]
    plant_params, x0, stepper_settings = plant_parameters_from_fmu(system["instances"]["plant"]["parameters"])
    setup = ClosedLoopSetup(
        plant=plant_params, initial_state=x0, stepper=stepper_settings,
        controller=controller_parameters_from_fmu(system["instances"]["controller"]["parameters"]))
    scheme = SamplingScheme(step_size=experiment["step_size"], stop_time=experiment["stop_time"],
                            start_time=experiment["start_time"], coupling=experiment["algorithm"],
                            order=tuple(experiment["order"]), record_every=_CLOSED_LOOP_RECORD_EVERY)
    trace = simulate_sampled(setup, scheme)
    if not trace.completed:
        raise RuntimeError(f"{case.name}: the closed loop failed: {trace.message}")
    columns = trace.columns()
    time = columns.pop("time")
    settings = {"generator": "fmu_src.closed_loop.simulate_sampled", "system": system,
                "validation": {**TIGHT, "prefix": None}}
    return Trace.from_columns(time, columns), None, settings


def case_system(name: str) -> dict[str, Any]:
    """``settings["system"]`` of case ``name``, without running its generator.

    Experiment, instances (FMU model name and start values) and connections
    of the co-simulation that must reproduce the case's reference trace.
    """
    case = case_definition(name)
    if case.kind in ("plant-sampled", "plant-exact"):
        return _plant_system(case, exact=case.kind == "plant-exact")
    if case.kind == "controller":
        return _controller_system()
    return _closed_loop_system(case.rho)


def _options(case: CaseDefinition, reference: Trace, settings: Mapping[str, Any]) -> ExperimentOptions:
    experiment = settings["system"]["experiment"]
    exact = case.kind == "plant-exact"
    # RelTol / AbsTol: the tolerances the reference was made with; 0 for fixed-step generators
    return ExperimentOptions(start_time=experiment["start_time"], stop_time=experiment["stop_time"],
                             step_size=experiment["step_size"],
                             rel_tol=EXACT_RTOL if exact else 0.0,
                             abs_tol=EXACT_ATOL if exact else None)


_GENERATORS: dict[str, Callable[[CaseDefinition], tuple]] = {
    "plant-sampled": lambda case: _plant_case(case, exact=False),
    "plant-exact": lambda case: _plant_case(case, exact=True),
    "controller": _controller_case,
    "closed-loop": _closed_loop_case,
}


def generate_case(name: str, *, command: str = COMMAND) -> CrossCheckCase:
    """Compute reference case ``name`` (see :data:`CASES`) in memory.

    Parameters
    ----------
    name : str
    command : str
        The command line recorded in the provenance.

    Returns
    -------
    CrossCheckCase
        Reference trace, inputs (or None), experiment options and provenance;
        ``provenance.settings`` holds ``description``, ``kind``, ``generator``,
        ``system`` and ``validation`` (module docstring).
    """
    case = case_definition(name)
    reference, inputs, settings = _GENERATORS[case.kind](case)
    settings = {"description": case.description, "kind": case.kind, **settings}
    return CrossCheckCase(name=case.name, reference=reference, inputs=inputs,
                          options=_options(case, reference, settings),
                          provenance=Provenance.now(command=command, settings=settings))


@dataclass(frozen=True)
class WrittenCase:
    """What :func:`generate_references` wrote for one case.

    Attributes
    ----------
    name : str
    paths : dict
        ``{"ref", "opt", "json"}`` and ``"in"`` -> Path.
    sizes : dict
        File name -> size (bytes).
    """

    name: str
    paths: Mapping[str, Path]
    sizes: Mapping[str, int]


def generate_references(out_dir: str | Path, *, names: Sequence[str] | None = None,
                        command: str = COMMAND) -> list[WrittenCase]:
    """Generate and write reference cases.

    Parameters
    ----------
    out_dir : str or Path
        Directory for the files (created if missing).
    names : sequence of str, optional
        Cases to write; all of :data:`CASES` by default.
    command : str
        The command line recorded in each provenance.

    Returns
    -------
    list of WrittenCase

    Raises
    ------
    ConfigError
        An unknown case name, or a file that would exceed 1 MB (nothing is
        decimated silently: the output intervals are chosen to fit).
    """
    selected = list(CASE_NAMES if names is None else names)
    for name in selected:
        case_definition(name)
    written = []
    for name in selected:
        case = generate_case(name, command=command)
        paths = write_case(out_dir, case, decimate=False)
        sizes = {path.name: path.stat().st_size for path in paths.values()}
        _log.info("%s: %s", name, ", ".join(f"{file} {size} B" for file, size in sizes.items()))
        written.append(WrittenCase(name=name, paths=paths, sizes=sizes))
    return written


def case_system_data(settings: Mapping[str, Any], fmus: Mapping[str, str | Path], *,
                     parameter_overrides: Mapping[str, Any] | None = None,
                     record: Sequence[str] | None = None) -> dict[str, Any]:
    """The co-simulation that re-creates a case, as :func:`cosim.master.loading.system_from_dict` data.

    Parameters
    ----------
    settings : mapping
        ``provenance.settings`` of the case.
    fmus : mapping
        Model name (``PendulumPlant``, ``RNFCController``, ``player``) -> FMU path.
    parameter_overrides : mapping, optional
        ``{"instance.variable": value}`` start values that replace the case's
        (e.g. a perturbed ``plant.m1``).
    record : sequence of str, optional
        ``output.variables``; all outputs by default.

    Returns
    -------
    dict
        With absolute FMU paths, so any ``base_dir`` works.
    """
    system = settings["system"]
    instances = {}
    for instance_name, entry in system["instances"].items():
        model = entry["model"]
        if model not in fmus:
            raise ConfigError(f"no FMU given for model '{model}' (instance '{instance_name}'); "
                              f"given: {', '.join(fmus)}")
        instances[instance_name] = {"fmu": str(Path(fmus[model]).resolve()),
                                    "parameters": dict(entry["parameters"])}
    for qualified, value in dict(parameter_overrides or {}).items():
        instance_name, _, variable = qualified.partition(".")
        if instance_name not in instances or not variable:
            raise ConfigError(f"parameter override '{qualified}': no instance '{instance_name}'")
        instances[instance_name]["parameters"][variable] = value
    data = {"experiment": dict(system["experiment"]), "instances": instances,
            "connections": [dict(c) for c in system["connections"]]}
    if record is not None:
        data["output"] = {"variables": list(record)}
    return data


def format_command(argv: Sequence[str]) -> str:
    """A shell-quoted command line for the provenance."""
    return " ".join(shlex.quote(part) for part in argv)
