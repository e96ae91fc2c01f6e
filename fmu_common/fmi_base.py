"""The FMI 2.0 face of the adapters' boundary, over pythonfmu 0.7.0 (`Fmi2Slave`).

This module holds no physics and no control math. It provides

* `UnitReal`: pythonfmu 0.7.0's `Real` with the ``unit`` attribute it lacks;
* `ProjectSlave`: `Fmi2Slave` with the body of `SlaveCore` (fmu_common/slave_core.py: the part
  both faces share; copied in by `with_core`, not inherited, to keep pythonfmu's per-instantiate
  leak at its size). It sets a GUID that is stable per source version, checks at instantiate that the
  imported code is the copy bundled in this FMU, writes ``UnitDefinitions`` and output
  dependencies into the modelDescription, refuses changes to fixed parameters after
  initialisation, and turns every Python exception into a logged message plus an FMI status;
* `Status`: the status enum the adapters log with (here `Fmi2Status`).

The FMI 3.0 face is fmu_common/fmi3_base.py; the adapters import whichever face the build
names (``from fmu_common.fmi_base import ...`` is rewritten to the FMU's bundle package). It
imports nothing from ``fmu_src``. The build (`cosim.fmus.build`) copies it into each
FMU's uniquely named bundle package, next to the copy of ``fmu_src``, so that its
``__file__`` tells which bundle is running.

pythonfmu 0.7.0 status mapping (measured): an exception raised from any callback becomes
``fmi2Fatal``; ``do_step`` returning False becomes ``fmi2Discard``; the return value of
``exit_initialization_mode`` is ignored. There is no way to return ``fmi2Error``, so
failures that are not a discarded step return ``fmi2Fatal``. Messages queued with
`Fmi2Slave.log` reach the importer only when it instantiated with ``loggingOn=True``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable
from xml.etree.ElementTree import Element

import pythonfmu
from pythonfmu import Fmi2Slave
from pythonfmu._version import __version__ as PYTHONFMU_VERSION
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, ScalarVariable

from .slave_core import (BUILD_INFO_FILE, UNIT_DEFINITIONS, FMUCallFailed, SlaveCore, VariableSpec, with_core,  # noqa: F401
                         _fmi_boundary, _reset_wrapper_state, step_time_text)

__all__ = [
    "UNIT_DEFINITIONS",
    "VariableSpec",
    "UnitReal",
    "ProjectSlave",
    "FMUCallFailed",
    "BUILD_INFO_FILE",
    "Status",
    "step_time_text",
]

#: the status enum the adapters log with
Status = Fmi2Status

_CAUSALITY = {name: Fmi2Causality[name] for name in ("parameter", "input", "output")}
_VARIABILITY = {name: Fmi2Variability[name] for name in ("fixed", "tunable", "continuous", "discrete")}


class UnitReal(Real):
    """pythonfmu `Real` that also writes the ``unit`` attribute."""

    def __init__(self, name: str, *, unit: str | None = None, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        if self.unit is not None:
            node.find("Real").set("unit", self.unit)
        return node


@with_core
class ProjectSlave(Fmi2Slave):
    """Common base of the project's FMI 2.0 slaves (abstract: subclasses define `_do_step`).

    Class attributes a subclass sets: ``build_info`` and ``unit_definitions`` (`SlaveCore`).
    """

    fmi_prefix = "fmi2"
    status = Fmi2Status
    binary_platform = "linux64"

    def __init__(self, **kwargs):
        Fmi2Slave.__init__(self, **kwargs)
        self._init_core()
        #: what `_launcher_do_step`'s step raised, for the next `do_step` to raise
        self._step_failure: BaseException | None = None
        self._offer_self_to_launcher()

    def _wrapper_identity(self) -> tuple[str, str, str]:
        return "pythonfmu", PYTHONFMU_VERSION, str(Path(pythonfmu.__file__).parent)

    def _new_variable(self, spec: VariableSpec, *, getter: Callable, setter: Callable | None) -> ScalarVariable:
        kwargs = dict(
            causality=_CAUSALITY[spec.causality],
            variability=_VARIABILITY[spec.effective_variability],
            description=spec.description,
            getter=getter,
            setter=setter,
        )
        if spec.causality == "output":
            kwargs["initial"] = Fmi2Initial.exact
        if spec.kind == "Real":
            return UnitReal(spec.name, unit=spec.unit, **kwargs)
        if spec.kind == "Integer":
            return Integer(spec.name, **kwargs)
        return Boolean(spec.name, **kwargs)

    # ------------------------------------------------------------------ FMI callbacks
    @_fmi_boundary("fmi2SetupExperiment")
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._set_start_time(start_time)

    @_fmi_boundary("fmi2EnterInitializationMode")
    def enter_initialization_mode(self):
        pass

    @_fmi_boundary("fmi2ExitInitializationMode")
    def exit_initialization_mode(self):
        self._exit_initialization()

    def do_step(self, current_time: float, step_size: float) -> bool:
        """False (fmi2Discard) for a refused step; the subclass's `_do_step` decides.

        The step itself is `_launcher_do_step`'s, which the launcher calls directly in a Python host;
        here, a failure it kept (from that call or from this one's) is raised for pythonfmu's wrapper.
        """
        try:  # the FMI boundary of `_fmi_boundary`, inline (once per step)
            if self._step_failure is None:
                stepped = self._launcher_do_step(current_time, step_size)
                if stepped is not None:
                    return stepped
            failure, self._step_failure = self._step_failure, None
            raise failure
        except BaseException as exc:
            self._boundary_failure("fmi2DoStep", exc)

    def _launcher_do_step(self, current_time: float, step_size: float) -> bool | None:
        """The step: called by the launcher's fmi2DoStep in a Python host (launcher.c, step_in_process),
        and by `do_step` in any other.

        The subclass's `_do_step`, its result as a bool (pythonfmu's truth test). When it raises, the
        exception is kept and None returned; the launcher then calls pythonfmu's fmi2DoStep, whose
        `do_step` raises it, so that the failure takes pythonfmu's own path (its fmi2Fatal and
        message, and the release of its references that `_boundary_failure` balances).
        """
        try:
            if not self._initialized:
                self._raise_logged("fmi2DoStep called before exitInitializationMode")
            # a bool in any case: None means that the step failed (pythonfmu reads a step's None as False)
            return bool(self._do_step(float(current_time), float(step_size)))
        except BaseException as exc:
            self._step_failure = exc
            return None

    @_fmi_boundary("fmi2Terminate")
    def terminate(self):
        pass

    get_real = SlaveCore._get_reals  # the per-step path, boundary inline

    def _other_reals_get(self, vrs):
        return super().get_real(vrs)

    @_fmi_boundary("fmi2GetInteger")
    def get_integer(self, vrs):
        return super().get_integer(vrs)

    @_fmi_boundary("fmi2GetBoolean")
    def get_boolean(self, vrs):
        return super().get_boolean(vrs)

    @_fmi_boundary("fmi2GetString")
    def get_string(self, vrs):
        return super().get_string(vrs)

    set_real = SlaveCore._set_reals  # the per-step path, boundary inline

    def _other_reals_set(self, vrs, values):
        return super().set_real(vrs, values)

    @_fmi_boundary("fmi2SetInteger")
    def set_integer(self, vrs, values):
        return super().set_integer(vrs, values)

    @_fmi_boundary("fmi2SetBoolean")
    def set_boolean(self, vrs, values):
        return super().set_boolean(vrs, values)

    @_fmi_boundary("fmi2SetString")
    def set_string(self, vrs, values):
        return super().set_string(vrs, values)

    @_fmi_boundary("fmi2GetFMUstate")
    def _get_fmu_state(self) -> dict:
        return self._fmu_state()

    @_fmi_boundary("fmi2SetFMUstate")
    def _set_fmu_state(self, state: dict) -> None:
        self._restore_fmu_state(state)

    # ------------------------------------------------------------------ model description
    def to_xml(self, model_options: dict | None = None) -> Element:
        root = super().to_xml(model_options or {})
        info = type(self).build_info
        if info is not None:
            root.set("version", info["project_version"])
        root.set("generationTool", self._generation_tool(f"PythonFMU {PYTHONFMU_VERSION}"))

        # FMI 2.0 schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
        definitions = self._unit_definitions_element()
        if definitions is not None:
            position = list(root).index(root.find("CoSimulation")) + 1
            root.insert(position, definitions)

        # Outputs are states, or values sampled at the start of the last step: no direct
        # feedthrough from any input, so importers see no algebraic loop.
        outputs = root.find("ModelStructure/Outputs")
        if outputs is not None:
            for unknown in outputs:
                unknown.set("dependencies", "")
        return root
