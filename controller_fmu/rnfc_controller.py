"""FMI 2.0 co-simulation adapter of the robust neuro-fuzzy controller (slave class `RNFCController`).

Declares the variables and forwards to `fmu_src.rnfc`; no control math here.

Semantics (FMU_SRC_API.md, "Co-simulation semantics"): ``doStep(t, h)`` samples the inputs
set before the call and runs ``controller.step(t, h, x)``. The outputs after the step are
that sample's values (u, qd, e, u_r computed at t: the command held over [t, t + h]), with
ise and the adaptation diagnostics after the update. Before the first step (also in
initialization mode) the outputs are a preview ``controller.control(t_start, x)`` from the
current inputs, with ise = 0.

``r_weight`` = 0 (the default) means R = 2 rho^2 I, the paper's choice.

The build (`cosim.fmu_build`) turns this file into a uniquely named slave module, with
its ``fmu_src`` and ``fmu_common.fmi_base`` imports rewritten to the FMU's bundle
package and `BUILD_INFO` filled in.
"""
from __future__ import annotations

import math
import re

from pythonfmu.enums import Fmi2Status

from fmu_src.reference import ReferenceTrajectory, Sinusoid
from fmu_src.rnfc import RNFCController as RNFCModel
from fmu_src.rnfc import RNFCParameters, sample_layout
from fmu_common.fmi_base import ProjectSlave, VariableSpec

#: Filled in by the build; None when the adapter runs from the source tree.
BUILD_INFO = None

_DEFAULT_PARAMETERS = RNFCParameters()
_DEFAULT_REFERENCE = ReferenceTrajectory.paper()

STATE_INPUTS = (
    VariableSpec("q1", "Real", "input", "measured plant angle q1 (sampled at the start of each step)", "rad"),
    VariableSpec("dq1", "Real", "input", "measured plant angular velocity dq1", "rad/s"),
    VariableSpec("q2", "Real", "input", "measured plant angle q2", "rad"),
    VariableSpec("dq2", "Real", "input", "measured plant angular velocity dq2", "rad/s"),
)
REFERENCE_INPUTS = tuple(
    VariableSpec(f"{prefix}qd{i}_in", "Real", "input",
                 f"external reference: {text} of target {i} (used when external_reference is true)", unit)
    for i in (1, 2)
    for prefix, text, unit in (("", "value", "rad"), ("d", "first derivative", "rad/s"),
                               ("dd", "second derivative", "rad/s2"))
)
INPUTS = STATE_INPUTS + REFERENCE_INPUTS
_INPUT_NAMES = tuple(spec.name for spec in INPUTS)
_STATE_INPUT_NAMES = tuple(spec.name for spec in STATE_INPUTS)

OUTPUTS = (
    VariableSpec("u1", "Real", "output", "control force u1 (17), held over the step that computed it", "N"),
    VariableSpec("u2", "Real", "output", "control force u2 (17)", "N"),
    VariableSpec("qd1", "Real", "output", "reference qd1 at the sample time", "rad"),
    VariableSpec("qd2", "Real", "output", "reference qd2 at the sample time", "rad"),
    VariableSpec("e1", "Real", "output", "tracking error qd1 - q1 at the sample time", "rad"),
    VariableSpec("e2", "Real", "output", "tracking error qd2 - q2 at the sample time", "rad"),
    VariableSpec("ise1", "Real", "output", "running integral of e1^2 dt (left rectangle rule)", "rad2.s"),
    VariableSpec("ise2", "Real", "output", "running integral of e2^2 dt", "rad2.s"),
    VariableSpec("ur1", "Real", "output",
                 "robust term u_r1 = -(R^-1 B^T P e)_1 of (25), an acceleration (G_hat^-1 u_r is the force)",
                 "rad/s2"),
    VariableSpec("ur2", "Real", "output", "robust term u_r2 of (25)", "rad/s2"),
    VariableSpec("phi_norm", "Real", "output", "Frobenius norm of phi (direct consequents)", "N"),
    VariableSpec("theta_norm", "Real", "output", "Frobenius norm of theta (f_hat consequents)", "rad/s2"),
    VariableSpec("w_norm", "Real", "output", "Frobenius norm of w (G_hat consequents)", "rad/(N.s2)"),
    VariableSpec("g_hat_margin", "Real", "output",
                 "min_i (g_ii - sum_j!=i |g_ij|) of G_hat at the last sample: > 0 means invertible",
                 "rad/(N.s2)"),
)

#: the last outputs, computed from the adapted parameters when first read
_DIAGNOSTICS = ("phi_norm", "theta_norm", "w_norm", "g_hat_margin")

#: FMI name -> RNFCParameters field (only where they differ)
_FIELD = {"lambda": "lam"}

DESIGN_PARAMETERS = (
    VariableSpec("rho", "Real", "parameter", "attenuation level rho of (29) (> 0)", "1"),
    VariableSpec("lambda", "Real", "parameter", "weight of the direct control in (17), in [0, 1]", "1"),
    VariableSpec("alpha", "Real", "parameter", "adaptation gain of phi, law (26) (> 0)", "1"),
    VariableSpec("beta", "Real", "parameter", "adaptation gain of theta, law (27) (> 0)", "1"),
    VariableSpec("gamma", "Real", "parameter", "adaptation gain of w, law (28) (> 0)", "1"),
    VariableSpec("q_weight", "Real", "parameter", "Q = q_weight I in (29) (> 0)", "1"),
    VariableSpec("r_weight", "Real", "parameter",
                 "R = r_weight I in (25), (29); 0 means 2 rho^2 (the paper); condition (33): r_weight <= 2 rho^2",
                 "1"),
    VariableSpec("alpha1", "Real", "parameter", "reference model h(s) = s^2 + alpha1 s + alpha2 (> 0)", "1/s"),
    VariableSpec("alpha2", "Real", "parameter", "reference model h(s) = s^2 + alpha1 s + alpha2 (> 0)", "1/s2"),
    VariableSpec("mf_count", "Integer", "parameter", "Gaussian sets per input (>= 2); mf_count^4 rules"),
    VariableSpec("mf_span", "Real", "parameter", "set centres evenly spaced in [-mf_span, mf_span] (> 0)", "1"),
    VariableSpec("mf_width", "Real", "parameter", "standard deviation of every Gaussian set (> 0)", "1"),
    VariableSpec("g0", "Real", "parameter", "initial w_ii (G_hat starts at g0 I), in [g_min, g_max]", "rad/(N.s2)"),
    VariableSpec("g_min", "Real", "parameter", "lower projection bound on w_ii (> 0)", "rad/(N.s2)"),
    VariableSpec("g_max", "Real", "parameter", "upper projection bound on w_ii (> g_min)", "rad/(N.s2)"),
    VariableSpec("w_offdiag_max", "Real", "parameter",
                 "projection bound on |w_ij|, i != j; (m - 1) w_offdiag_max < g_min", "rad/(N.s2)"),
    VariableSpec("phi_max", "Real", "parameter", "Euclidean bound on each row of phi, (21) (> 0)", "N"),
    VariableSpec("theta_max", "Real", "parameter", "Euclidean bound on each row of theta, (22) (> 0)", "rad/s2"),
    VariableSpec("adaptation", "Boolean", "parameter", "adapt phi, theta and w; false freezes them (ablations)"),
)
REFERENCE_PARAMETERS = tuple(
    VariableSpec(f"qd{i}_{part}", "Real", "parameter",
                 f"internal reference qd{i} = offset + amplitude sin(frequency t + phase): {part}", unit)
    for i in (1, 2)
    for part, unit in (("amplitude", "rad"), ("frequency", "rad/s"), ("phase", "rad"), ("offset", "rad"))
)
PARAMETERS = DESIGN_PARAMETERS + REFERENCE_PARAMETERS + (
    VariableSpec("external_reference", "Boolean", "parameter",
                 "true: the inputs qd1_in ... ddqd2_in replace the internal reference generator"),
)

_OUTPUT_INDEX = {spec.name: index for index, spec in enumerate(OUTPUTS)}

# Where the outputs u1, u2, qd1, qd2, e1, e2, ur1, ur2 sit in a controller sample
# (fmu_src.rnfc.RNFCController.advance); e = [e1, e1', e2, e2'].
_LAYOUT = sample_layout(2)
_U, _YD, _E, _UR = (_LAYOUT[name].start for name in ("u", "yd", "error", "robust_term"))


def _parameter_defaults() -> dict:
    defaults = {}
    for spec in DESIGN_PARAMETERS:
        value = getattr(_DEFAULT_PARAMETERS, _FIELD.get(spec.name, spec.name))
        defaults[spec.name] = 0.0 if (spec.name == "r_weight" and value is None) else value
    for i, component in enumerate(_DEFAULT_REFERENCE.components, start=1):
        for part in ("amplitude", "frequency", "phase", "offset"):
            defaults[f"qd{i}_{part}"] = float(getattr(component, part))
    defaults["external_reference"] = False
    return defaults


class RNFCController(ProjectSlave):
    """The RNFC of Lin & Chen for the 2-D pendulum (m = 2), as a co-simulation slave."""

    build_info = BUILD_INFO
    description = "Robust neuro-fuzzy controller (RNFC) of Lin & Chen, sampled and held per step"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._declare_variables(parameters=PARAMETERS, defaults=_parameter_defaults(), inputs=INPUTS,
                                outputs=OUTPUTS)

        # constructed lazily: the build instantiates this class only to read start values
        self._controller: RNFCModel | None = None
        self._controller_key = None
        self._preview_key = None
        self._preview: list[float] = []
        self._time = 0.0

    # ------------------------------------------------------------------ helpers
    def _make_controller(self) -> RNFCModel:
        """The fmu_src controller for the current parameter values (cached while they hold)."""
        key = tuple(self._parameter_values().items())
        if self._controller is None or key != self._controller_key:
            fields = {
                _FIELD.get(spec.name, spec.name): getattr(self, "_v_" + spec.name) for spec in DESIGN_PARAMETERS
            }
            reference = ReferenceTrajectory(tuple(self._sinusoid(i) for i in (1, 2)))
            self._controller = RNFCModel(RNFCParameters(**fields), reference=reference)
            self._controller_key = key
        return self._controller

    def _sinusoid(self, i: int) -> Sinusoid:
        values = {part: getattr(self, f"_v_qd{i}_{part}") for part in ("amplitude", "frequency", "phase", "offset")}
        try:
            return Sinusoid(**values)
        except ValueError as exc:
            # fmu_src names the field ("amplitude ..."); the FMI name says which target
            raise ValueError(f"qd{i}_{exc}") from None

    def _state_input(self) -> list[float]:
        return [self._v_q1, self._v_dq1, self._v_q2, self._v_dq2]

    def _external_reference(self):
        if not self._v_external_reference:
            return None
        return (
            [self._v_qd1_in, self._v_qd2_in],
            [self._v_dqd1_in, self._v_dqd2_in],
            [self._v_ddqd1_in, self._v_ddqd2_in],
        )

    @staticmethod
    def _output_list(sample, ise, diagnostics) -> list[float]:
        """The outputs, in OUTPUTS order, from a controller sample (floats) and the ise."""
        return [
            sample[_U], sample[_U + 1], sample[_YD], sample[_YD + 1], sample[_E], sample[_E + 2],
            ise[0], ise[1], sample[_UR], sample[_UR + 1],
        ] + ([None] * len(_DIAGNOSTICS) if diagnostics is None
             else [diagnostics[name] for name in _DIAGNOSTICS])

    def _materialized_outputs(self) -> list[float]:
        """The outputs with the lazily computed diagnostics filled in (for the FMU state)."""
        if None in self._outputs:
            self._fill_derived_outputs(self._outputs)
        return list(self._outputs)

    # ------------------------------------------------------------------ outputs
    def _fill_derived_outputs(self, outputs: list) -> None:
        """The adaptation diagnostics of the last step, computed when first read.

        The norms of phi, theta and w cost about a third of a controller step; the
        parameters do not change between the step and the read, so the values are the
        same as if computed in the step.
        """
        diagnostics = self._controller.diagnostics()
        outputs[-len(_DIAGNOSTICS):] = [diagnostics[name] for name in _DIAGNOSTICS]

    def _preview_outputs(self) -> list[float]:
        """``control(t_start, x_in)`` with ise = 0, from the current inputs and parameters."""
        inputs = tuple(getattr(self, "_v_" + spec.name) for spec in INPUTS)
        key = (tuple(self._parameter_values().items()), self._start_time, inputs)
        if key != self._preview_key:
            try:
                controller = self._make_controller()
                x = self._state_input()
                sample = controller.control_sample(self._start_time, x, reference=self._external_reference())
                self._preview = self._output_list(sample, (0.0, 0.0), controller.diagnostics(x=x))
            except (ValueError, FloatingPointError, ZeroDivisionError):
                # invalid parameters (exitInitializationMode reports them) or inputs not set yet
                self._preview = [math.nan] * len(OUTPUTS)
            self._preview_key = key
        return self._preview

    # ------------------------------------------------------------------ initialisation
    def _initialize(self) -> None:
        self._make_controller()
        self._outputs = None
        self._time = self._start_time

    def _translate_message(self, message: str) -> str:
        return re.sub(r"\blam\b", "lambda", message)

    def _time_for_log(self) -> float:
        return self._time

    # ------------------------------------------------------------------ stepping
    def _do_step(self, current_time: float, step_size: float) -> bool:
        self._time = current_time
        # set_real checked the inputs when they were set; the reference inputs count
        # only when they are used (the set is empty in a normal run: one test per step)
        if self._nonfinite_inputs:
            problem = self._nonfinite_input_problem(
                _INPUT_NAMES if self._v_external_reference else _STATE_INPUT_NAMES, current_time)
            if problem is not None:
                self.log(problem, Fmi2Status.discard)
                return False
        controller = self._controller
        reference = self._external_reference() if self._v_external_reference else None
        try:
            sample = controller.advance(current_time, step_size,
                                        [self._v_q1, self._v_dq1, self._v_q2, self._v_dq2], reference=reference)
        except (ValueError, FloatingPointError, ZeroDivisionError) as exc:
            # refused sample (bad h, non-finite control): the controller kept its state
            return self._discard_step(current_time, step_size, exc)
        self._outputs = self._output_list(sample, controller.ise_values, None)
        return True

    # ------------------------------------------------------------------ FMU state
    def _get_state(self) -> dict:
        return {**self._common_state(),
                "outputs": None if self._outputs is None else self._materialized_outputs(),
                "controller": None if not self._initialized else self._controller.get_state()}

    def _set_state(self, state: dict) -> None:
        self._restore_common_state(state)
        self._outputs = None if state["outputs"] is None else list(state["outputs"])
        self._preview_key = None
        if state["controller"] is not None:
            self._make_controller().set_state(state["controller"])
        else:
            # a state from before initialisation: a pristine controller
            self._controller = None
