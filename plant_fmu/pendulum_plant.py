"""FMI 2.0 co-simulation adapter of the 2-D inverted pendulum (slave class `PendulumPlant`).

Declares the variables and forwards to `fmu_src.pendulum`; no physics here.

Semantics (FMU_SRC_API.md, "Co-simulation semantics"): the outputs after
``doStep(t, h)`` are the state at t + h; before the first step (also in initialization
mode) they are the initial state given by ``q1_0 ... dq2_0``.

The build (`cosim.fmu_build`) turns this file into a uniquely named slave module, with
its ``fmu_src`` and ``fmu_common.fmi_base`` imports rewritten to the FMU's bundle
package and `BUILD_INFO` filled in.
"""
from __future__ import annotations

import math

from pythonfmu.enums import Fmi2Status

from fmu_src.pendulum import (
    DEFAULT_DIVERGENCE_LIMIT,
    STATE_NAMES,
    PendulumModel,
    PendulumParameters,
    PendulumStepper,
    StepperSettings,
)
from fmu_common.fmi_base import ProjectSlave, VariableSpec, step_time_text

#: Filled in by the build; None when the adapter runs from the source tree.
BUILD_INFO = None

#: integrator (FMI Integer) -> StepperSettings.method
INTEGRATORS = ("rk4", "adaptive")

_DEFAULT_PARAMETERS = PendulumParameters()
_DEFAULT_SETTINGS = StepperSettings()

#: paper, section 6: q1(0) = q2(0) = 0.2 rad, zero velocities
DEFAULT_INITIAL_STATE = (0.2, 0.0, 0.2, 0.0)
#: |q1| or |q2| beyond this [rad] discards the step: the pendulum has fallen over

_STATE_UNITS = {"q1": "rad", "dq1": "rad/s", "q2": "rad", "dq2": "rad/s"}
_STATE_TEXT = {
    "q1": "rotation angle about the X direction",
    "dq1": "angular velocity of q1",
    "q2": "rotation angle about the Y direction",
    "dq2": "angular velocity of q2",
}

INPUTS = (
    VariableSpec("u1", "Real", "input", "force on the carriage in X direction, held over the step", "N"),
    VariableSpec("u2", "Real", "input", "force on the carriage in Y direction, held over the step", "N"),
)
_INPUT_NAMES = tuple(spec.name for spec in INPUTS)
OUTPUTS = tuple(
    VariableSpec(name, "Real", "output", f"{_STATE_TEXT[name]} (state at the end of the last step)", _STATE_UNITS[name])
    for name in STATE_NAMES
) + (
    VariableSpec("energy", "Real", "output",
                 "mechanical energy qd^T H qd / 2 + m1 g l cos q1 cos q2 of the output state", "J"),
)
PARAMETERS = (
    VariableSpec("m0", "Real", "parameter", "mass of the carriage (> 0)", "kg"),
    VariableSpec("m1", "Real", "parameter", "mass of the pendulum (> 0)", "kg"),
    VariableSpec("l", "Real", "parameter", "half-length of the pendulum (> 0)", "m"),
    VariableSpec("g", "Real", "parameter", "gravitational acceleration (>= 0)", "m/s2"),
) + tuple(
    VariableSpec(f"{name}_0", "Real", "parameter", f"initial value of {name}", _STATE_UNITS[name])
    for name in STATE_NAMES
) + (
    VariableSpec("disturbance", "Boolean", "parameter",
                 "apply the paper's friction/disturbance d(qd, t) of section 6"),
    VariableSpec("disturbance_scale", "Real", "parameter", "factor applied to d(qd, t)", "1"),
    VariableSpec("integrator", "Integer", "parameter",
                 "0: fixed-step RK4 with ceil(h / max_substep) substeps; 1: adaptive (solve_ivp DOP853)"),
    VariableSpec("max_substep", "Real", "parameter", "largest RK4 substep (> 0)", "s"),
    VariableSpec("rtol", "Real", "parameter", "relative tolerance of the adaptive integrator (> 0)", "1"),
    VariableSpec("atol", "Real", "parameter", "absolute tolerance of the adaptive integrator (>= 0)", "1"),
    VariableSpec("divergence_limit", "Real", "parameter",
                 "a step that ends with |q1| or |q2| above this is discarded (> 0)", "rad"),
)


class PendulumPlant(ProjectSlave):
    """The 2-D inverted pendulum of Lin & Chen, section 6, as a co-simulation slave."""

    build_info = BUILD_INFO
    description = "2-D inverted pendulum of Lin & Chen (section 6) with RK4 or adaptive integration"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        defaults = {
            "m0": _DEFAULT_PARAMETERS.m0,
            "m1": _DEFAULT_PARAMETERS.m1,
            "l": _DEFAULT_PARAMETERS.l,
            "g": _DEFAULT_PARAMETERS.g,
            "disturbance": _DEFAULT_PARAMETERS.disturbance,
            "disturbance_scale": _DEFAULT_PARAMETERS.disturbance_scale,
            "integrator": INTEGRATORS.index(_DEFAULT_SETTINGS.method),
            "max_substep": _DEFAULT_SETTINGS.max_substep,
            "rtol": _DEFAULT_SETTINGS.rtol,
            "atol": _DEFAULT_SETTINGS.atol,
            "divergence_limit": DEFAULT_DIVERGENCE_LIMIT,
        }
        defaults.update({f"{name}_0": value for name, value in zip(STATE_NAMES, DEFAULT_INITIAL_STATE)})
        self._declare_variables(parameters=PARAMETERS, defaults=defaults, inputs=INPUTS, outputs=OUTPUTS)

        self._model: PendulumModel | None = None
        self._stepper: PendulumStepper | None = None
        self._preview_key = None
        self._preview: list[float] = []
        self._time = 0.0

    # ------------------------------------------------------------------ outputs
    def _fill_derived_outputs(self, outputs: list) -> None:
        # computed when read: the energy costs a third of an RK4 substep
        outputs[-1] = self._model.scalar_energy(*outputs[:4])

    def _initial_state(self) -> list[float]:
        return [getattr(self, f"_v_{name}_0") for name in STATE_NAMES]

    def _parameters(self) -> PendulumParameters:
        return PendulumParameters(
            m0=self._v_m0,
            m1=self._v_m1,
            l=self._v_l,
            g=self._v_g,
            disturbance=self._v_disturbance,
            disturbance_scale=self._v_disturbance_scale,
        )

    def _preview_outputs(self) -> list[float]:
        """Outputs before the first step: the initial state (valid in initialization mode)."""
        x0 = self._initial_state()
        key = (tuple(x0), self._v_m0, self._v_m1, self._v_l, self._v_g)
        if key != self._preview_key:
            try:
                energy = PendulumModel(self._parameters()).energy(x0)
            except ValueError:
                # invalid parameters: exitInitializationMode will report them
                energy = math.nan
            self._preview = x0 + [float(energy)]
            self._preview_key = key
        return self._preview

    def _publish(self) -> None:
        x = self._stepper.x.tolist()
        self._outputs = x + [None]  # energy: _fill_derived_outputs

    # ------------------------------------------------------------------ initialisation
    def _initialize(self) -> None:
        integrator = self._v_integrator
        if integrator not in (0, 1):
            raise ValueError(f"integrator must be 0 (fixed-step RK4) or 1 (adaptive), got {integrator!r}")
        limit = self._v_divergence_limit
        if not (math.isfinite(limit) and limit > 0.0):
            raise ValueError(f"divergence_limit must be finite and > 0, got {limit!r}")
        settings = StepperSettings(
            method=INTEGRATORS[integrator],
            max_substep=self._v_max_substep,
            rtol=self._v_rtol,
            atol=self._v_atol,
        )
        x0 = self._initial_state()
        for name, value in zip(STATE_NAMES, x0):
            if not math.isfinite(value):
                raise ValueError(f"{name}_0 must be finite, got {value!r}")
        self._model = PendulumModel(self._parameters())
        self._stepper = PendulumStepper(self._model, x0, t0=self._start_time, settings=settings)
        self._time = self._start_time
        self._publish()

    def _translate_message(self, message: str) -> str:
        if message.startswith("method must be"):
            return f"integrator: {message}"
        if message.startswith("x0 "):
            return f"initial state (q1_0, dq1_0, q2_0, dq2_0): {message}"
        return message

    def _time_for_log(self) -> float:
        return self._time

    # ------------------------------------------------------------------ stepping
    def _do_step(self, current_time: float, step_size: float) -> bool:
        self._time = current_time
        # set_real checked the inputs when they were set
        if self._nonfinite_inputs:  # empty in a normal run: one test per step
            problem = self._nonfinite_input_problem(_INPUT_NAMES, current_time)
            if problem is not None:
                self.log(problem, Fmi2Status.discard)
                return False
        stepper = self._stepper
        try:
            x = stepper.advance(self._v_u1, self._v_u2, step_size, current_time)
        except (ValueError, FloatingPointError, RuntimeError) as exc:
            # refused or failed step (bad h, non-finite result, earlier failure): the
            # stepper kept the state before the call
            return self._discard_step(current_time, step_size, exc)
        limit = self._v_divergence_limit
        if abs(x[0]) > limit or abs(x[2]) > limit:
            stepper.undo_step()
            self.log(
                f"fmi2DoStep at t = {step_time_text(current_time, step_size)} s, h = {step_size!r} s "
                f"discarded: the pendulum diverged to q1 = {x[0]:.4g} rad, q2 = {x[2]:.4g} "
                f"rad at t = {step_time_text(current_time + step_size, step_size)} s, beyond "
                f"divergence_limit = {limit:.6g} rad; "
                "the state stays that at the start of the step",
                Fmi2Status.discard,
            )
            return False
        self._outputs = [x[0], x[1], x[2], x[3], None]  # energy: _fill_derived_outputs
        return True

    # ------------------------------------------------------------------ FMU state
    def _get_state(self) -> dict:
        return {**self._common_state(),
                "stepper": None if self._stepper is None else self._stepper.get_state()}

    def _set_state(self, state: dict) -> None:
        rebuild = state["parameters"] != self._parameter_values() or self._stepper is None
        self._restore_common_state(state)
        if state["stepper"] is None:
            self._model = self._stepper = self._outputs = None
            return
        if rebuild:
            self._initialize()
            self._time = state["time"]  # _initialize() starts the clock at the start time
        self._stepper.set_state(state["stepper"])
        self._publish()
