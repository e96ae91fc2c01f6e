"""FMI boundary support shared by the two adapters (PendulumPlant, RNFCController).

This module holds no physics and no control math. It provides

* `VariableSpec` and `UnitReal`: variable declarations with units (pythonfmu 0.7.0's
  `Real` has no ``unit`` attribute);
* `ProjectSlave`: the common `Fmi2Slave` base. It sets a GUID that is stable per source
  version, checks at instantiate that the imported code is the copy bundled in this FMU,
  writes ``UnitDefinitions`` and output dependencies into the modelDescription, refuses
  changes to fixed parameters after initialisation, and turns every Python exception
  into a logged message plus an FMI status.

It imports nothing from ``fmu_src``. The build (`cosim.fmus.build`) copies it into each
FMU's uniquely named bundle package, next to the copy of ``fmu_src``, so that its
``__file__`` tells which bundle is running.

pythonfmu 0.7.0 status mapping (measured): an exception raised from any callback becomes
``fmi2Fatal``; ``do_step`` returning False becomes ``fmi2Discard``; the return value of
``exit_initialization_mode`` is ignored. There is no way to return ``fmi2Error``, so
failures that are not a discarded step return ``fmi2Fatal``. Messages queued with
`Fmi2Slave.log` reach the importer only when it instantiated with ``loggingOn=True``.
"""
from __future__ import annotations

import ctypes
import functools
import json
import math
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable
from xml.etree.ElementTree import Element, SubElement

import pythonfmu
from pythonfmu import Fmi2Slave
from pythonfmu._version import __version__ as PYTHONFMU_VERSION
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, ScalarVariable

__all__ = [
    "UNIT_DEFINITIONS",
    "VariableSpec",
    "UnitReal",
    "ProjectSlave",
    "FMUCallFailed",
    "BUILD_INFO_FILE",
]

#: Name of the JSON file in each FMU's resources folder written by the build.
BUILD_INFO_FILE = "build-info.json"

#: Every unit the adapters use -> its FMI 2.0 ``BaseUnit`` exponents (SI plus rad).
UNIT_DEFINITIONS: dict[str, dict[str, int]] = {
    "1": {},
    "s": {"s": 1},
    "kg": {"kg": 1},
    "m": {"m": 1},
    "m/s2": {"m": 1, "s": -2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "J": {"kg": 1, "m": 2, "s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "rad2.s": {"rad": 2, "s": 1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
    # the unit of G = H^-1 N: (rad/s2) per N
    "rad/(N.s2)": {"rad": 1, "kg": -1, "m": -1},
}

_CAUSALITY = {name: Fmi2Causality[name] for name in ("parameter", "input", "output")}
_CONVERTERS = {"Real": float, "Integer": int, "Boolean": bool}
_VARIABILITY = {name: Fmi2Variability[name] for name in ("fixed", "tunable", "continuous", "discrete")}


def step_time_text(time: float, step_size: float) -> str:
    """`time` (s) to the resolution of `step_size` for log messages: ``0.06``, not ``0.059999999999999998``.

    Times are ``t0 + k h`` computed in floating point; their last digits are rounding, not
    information, so a message shows as many decimals as the step size itself has.
    """
    if not (math.isfinite(time) and math.isfinite(step_size) and step_size > 0):
        return f"{time:.9g}"
    decimals = 0
    while decimals < 15 and abs(round(step_size, decimals) - step_size) > 1e-12 * step_size:
        decimals += 1
    text = f"{time:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


class FMUCallFailed(RuntimeError):
    """Raised out of a callback after its message was logged; pythonfmu reports fmi2Fatal."""


_py_incref = ctypes.pythonapi.Py_IncRef
_py_incref.argtypes = [ctypes.py_object]
_py_incref.restype = None


def _fmi_boundary(function: str):
    """Wrap a method the pythonfmu C wrapper calls: log any exception, then fail safely.

    pythonfmu 0.7.0's ``handle_py_exception`` releases its references to the slave class,
    the instance and the log queue (``cleanPyObject``) without clearing them, and the
    instance destructor releases them again: every exception that reaches the wrapper
    frees live objects one reference early, and after a few the host crashes (measured:
    a segmentation fault after 3-5 failed exitInitializationMode calls). Taking one extra
    reference to each right before the exception leaves balances that exactly; it is
    tied to pythonfmu 0.7.0, which the build pins and `_check_bundle` verifies.
    The per-step methods (``do_step``, ``get_real``, ``set_real``) do the same inline,
    through `ProjectSlave._boundary_failure`, which saves a call per FMI call.
    """
    def decorate(method):
        @functools.wraps(method)
        def wrapper(self, *args):
            try:
                return method(self, *args)
            except BaseException as exc:
                # BaseException too: a KeyboardInterrupt raised inside the FMU's code (the
                # host's Ctrl-C) reaches the C wrapper like any other exception
                self._boundary_failure(function, exc)
        return wrapper
    return decorate


@dataclass(frozen=True)
class VariableSpec:
    """Declaration of one FMI variable.

    Parameters
    ----------
    name : str
        FMI name.
    kind : {"Real", "Integer", "Boolean"}
    causality : {"parameter", "input", "output"}
    description : str
    unit : str, optional
        A key of `UNIT_DEFINITIONS` (Real only).
    variability : {"fixed", "tunable", "continuous", "discrete"}, optional
        Defaults: parameters "fixed", Real inputs/outputs "continuous", others "discrete".
    """

    name: str
    kind: str
    causality: str
    description: str
    unit: str | None = None
    variability: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("Real", "Integer", "Boolean"):
            raise ValueError(f"kind of {self.name!r} must be Real, Integer or Boolean, got {self.kind!r}")
        if self.causality not in _CAUSALITY:
            raise ValueError(f"causality of {self.name!r} must be one of {tuple(_CAUSALITY)}")
        if self.unit is not None and (self.kind != "Real" or self.unit not in UNIT_DEFINITIONS):
            raise ValueError(f"unit of {self.name!r} must be a known unit of a Real, got {self.unit!r}")

    @property
    def effective_variability(self) -> str:
        if self.variability is not None:
            return self.variability
        if self.causality == "parameter":
            return "fixed"
        return "continuous" if self.kind == "Real" else "discrete"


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


#: FMU libraries (paths) whose wrapper state is reset when this interpreter exits
_LIBRARIES_RESET_AT_EXIT: set[str] = set()


def _reset_wrapper_state(library: str) -> None:
    """Drop pythonfmu's process-wide PyState while the C++ runtime is still intact.

    pythonfmu 0.7.0 keeps a static ``std::shared_ptr<PyState>`` in the FMU library and
    clears it again from an ELF destructor (``finalizePythonInterpreter``) at process
    exit -- after the C++ static destructors have already destroyed that shared_ptr.
    The destructor then releases freed memory: valgrind shows the invalid access, and
    glibc aborted hosts at exit ("corrupted double-linked list", measured in this
    project's tests) depending on heap layout.  Calling the library's own exported
    ``finalizePythonInterpreter`` from Python's atexit, which runs before those C++
    destructors, empties the shared_ptr while it is alive, so the late call does
    nothing.  Live instances keep their own copies; a later instantiate makes a new one.
    """
    import os

    try:
        handle = ctypes.CDLL(library, mode=os.RTLD_NOLOAD | os.RTLD_NOW)
    except OSError:
        return  # already unloaded: its destructors have run, nothing is left to reset
    reset = getattr(handle, "finalizePythonInterpreter", None)
    if reset is not None:
        reset()


def _reset_wrapper_state_at_exit(resources: Path, model_identifier: str) -> None:
    import atexit
    import sys

    if not sys.platform.startswith("linux"):
        return  # Windows runs the reset from DllMain at DLL_PROCESS_DETACH, in order
    library = str(resources.parent / "binaries" / "linux64" / f"{model_identifier}.so")
    if library not in _LIBRARIES_RESET_AT_EXIT and Path(library).is_file():
        _LIBRARIES_RESET_AT_EXIT.add(library)
        atexit.register(_reset_wrapper_state, library)


def _bundle_hash(resources: Path) -> str | None:
    try:
        return json.loads((resources / BUILD_INFO_FILE).read_text(encoding="utf-8"))["source_hash"]
    except (OSError, ValueError, KeyError):
        return None


class ProjectSlave(Fmi2Slave):
    """Common base of the project's slaves (abstract: subclasses define `do_step`).

    Class attributes a subclass sets
    --------------------------------
    build_info : dict or None
        Written into the generated slave module by the build (keys ``source_hash``,
        ``guid``, ``project_version``, ``pythonfmu_version``, ``package``, ``module``);
        None when the adapter runs from the source tree.
    """

    build_info: dict | None = None

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        info = type(self).build_info
        if info is not None:
            self.guid = info["guid"]
            self.version = info["project_version"]
        else:
            # run from the source tree: stable, but marks the code as unbuilt
            self.guid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"rnfc-cosim:{type(self).__name__}:source-tree"))
        self._check_bundle()
        self._forget_duplicate_path_entries()
        if self.resources is not None:
            _reset_wrapper_state_at_exit(Path(self.resources).resolve(), type(self).__name__)
        self._initialized = False
        self._start_time = 0.0
        self._fixed_names: set[str] = set()
        # value reference -> getter/setter of each Real, for the per-step get_real/set_real
        self._real_getters: dict[int, Callable] = {}
        self._real_setters: dict[int, Callable] = {}
        # value reference -> position in self._outputs, and -> name for the inputs
        self._output_index: dict[int, int] = {}
        self._input_names: dict[int, str] = {}
        # value reference -> attribute of each Real input (set_real's per-step path)
        self._input_attributes: dict[int, str] = {}
        # inputs that hold a non-finite value: kept up to date by set_real, which checks
        # only the values just set, so that a doStep needs no check of its own
        self._nonfinite_inputs: set[str] = set()

    # ------------------------------------------------------------------ identity
    def _check_bundle(self) -> None:
        """Fail at instantiate unless the code running is this FMU's own copy.

        All FMUs in a process share one ``sys.modules``; the build gives each source
        version unique module and package names, and this check catches anything left.
        """
        info = type(self).build_info
        if info is None or self.resources is None:
            return
        resources = Path(self.resources).resolve()
        mine = _bundle_hash(resources)
        running_from = Path(__file__).resolve().parent.parent
        # build_info belongs to the code actually running (the class comes from the cached
        # module). The same names can be loaded from another folder (the FMU extracted
        # twice, by two importers, or the build's staging copy): harmless only if the
        # source hash is the same.
        running = info["source_hash"]
        if mine is None or running != mine:
            raise ImportError(
                f"{type(self).__name__}: the package {info['package']!r} already imported in "
                f"this process comes from {running_from} (source sha256 {running}), not from "
                f"this FMU's resources {resources} (source sha256 {mine}); refusing to run "
                "another FMU's code: load the two in separate processes"
            )
        if PYTHONFMU_VERSION != info["pythonfmu_version"]:
            raise ImportError(
                f"{type(self).__name__}: built with pythonfmu {info['pythonfmu_version']}, but "
                f"this process already imported pythonfmu {PYTHONFMU_VERSION} from "
                f"{Path(pythonfmu.__file__).parent} (all FMUs in a process share the name "
                "'pythonfmu'); load FMUs built with different pythonfmu versions in separate processes"
            )

    def _forget_duplicate_path_entries(self) -> None:
        """pythonfmu 0.7.0 prepends the resources folder to sys.path on every instantiate;
        keep one entry so that 200 instantiate/free cycles do not grow sys.path by 200."""
        if self.resources is None:
            return
        import sys
        first = True
        kept = []
        for entry in sys.path:
            if entry == self.resources:
                if not first:
                    continue
                first = False
            kept.append(entry)
        sys.path[:] = kept

    # ------------------------------------------------------------------ variables
    def _declare(self, spec: VariableSpec, *, getter: Callable, setter: Callable | None) -> ScalarVariable:
        """Register the variable of `spec` with its getter and setter; return it."""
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
            variable = UnitReal(spec.name, unit=spec.unit, **kwargs)
        elif spec.kind == "Integer":
            variable = Integer(spec.name, **kwargs)
        else:
            variable = Boolean(spec.name, **kwargs)
        if setter is None:
            # pythonfmu would otherwise add a setattr setter for any attribute of that name
            variable.setter = self._refuse_output(spec.name)
        if spec.causality == "parameter" and spec.effective_variability == "fixed":
            self._fixed_names.add(spec.name)
            variable.setter = self._guard_fixed(spec.name, setter)
        self.register_variable(variable, nested=False)
        if spec.kind == "Real":
            self._real_getters[variable.value_reference] = variable.getter
            self._real_setters[variable.value_reference] = variable.setter
        return variable

    def _declare_variables(self, *, parameters, defaults: dict, inputs, outputs) -> None:
        """Declare parameters (with their defaults), inputs (starting at 0) and outputs.

        Parameters and inputs are stored as ``_v_<name>`` attributes. Output ``i`` reads
        ``self._outputs[i]`` after the first step and ``self._preview_outputs()[i]`` before
        it; an entry left None is derived when first read (`_fill_derived_outputs`).
        """
        self._parameter_specs = tuple(parameters)
        self._input_specs = tuple(inputs)
        for spec in parameters:
            setattr(self, "_v_" + spec.name, defaults[spec.name])
            self._declare_attribute(spec, _CONVERTERS[spec.kind])
        for spec in inputs:
            setattr(self, "_v_" + spec.name, 0.0)
            vr = self._declare_attribute(spec, float).value_reference
            self._input_names[vr] = spec.name
            if spec.kind == "Real":
                self._input_attributes[vr] = "_v_" + spec.name
        self._outputs: list | None = None
        for index, spec in enumerate(outputs):
            self._output_index[self._declare(spec, getter=self._output_getter(index),
                                             setter=None).value_reference] = index

    def _parameter_values(self) -> dict:
        """FMI parameter name -> current value."""
        return {spec.name: getattr(self, "_v_" + spec.name) for spec in self._parameter_specs}

    def _common_state(self) -> dict:
        """The part of the FMU state both adapters share: start values, inputs and clock."""
        return {
            "parameters": self._parameter_values(),
            "inputs": {spec.name: getattr(self, "_v_" + spec.name) for spec in self._input_specs},
            "initialized": self._initialized,
            "start_time": self._start_time,
            "time": self._time,
        }

    def _restore_common_state(self, state: dict) -> None:
        """Undo `_common_state`."""
        for name, value in {**state["parameters"], **state["inputs"]}.items():
            setattr(self, "_v_" + name, value)
        self._nonfinite_inputs = {name for name, value in state["inputs"].items() if not math.isfinite(value)}
        self._start_time = state["start_time"]
        self._time = state["time"]
        self._initialized = state["initialized"]

    def _output_getter(self, index: int) -> Callable:
        def getter():
            outputs = self._outputs if self._outputs is not None else self._preview_outputs()
            if outputs[index] is None:
                self._fill_derived_outputs(outputs)
            return outputs[index]
        return getter

    def _preview_outputs(self) -> list:
        """Outputs before the first step (valid in initialization mode); subclasses define it."""
        raise NotImplementedError

    def _fill_derived_outputs(self, outputs: list) -> None:
        """Fill the None entries of `outputs`: outputs that a master reads only at output
        points (an energy, parameter norms) are computed then, not in every doStep."""
        raise NotImplementedError

    def _declare_attribute(self, spec: VariableSpec, convert: Callable) -> ScalarVariable:
        """Declare a parameter or input stored as the attribute of the same FMI name."""
        attribute = "_v_" + spec.name

        def getter():
            return getattr(self, attribute)

        def setter(value):
            setattr(self, attribute, convert(value))

        return self._declare(spec, getter=getter, setter=setter)

    def _refuse_output(self, name: str) -> Callable:
        def setter(value):
            self._raise_logged(f"{name} is an output and cannot be set")
        return setter

    def _guard_fixed(self, name: str, setter: Callable) -> Callable:
        def guarded(value):
            if self._initialized:
                self._raise_logged(
                    f"{name} is a fixed parameter: it cannot change after exitInitializationMode "
                    f"(attempted value {value!r})"
                )
            setter(value)
            self._on_parameter_change()
        return guarded

    def _on_parameter_change(self) -> None:
        """Hook: a start value changed before initialisation ended (outputs may depend on it)."""

    # ------------------------------------------------------------------ errors
    def _boundary_failure(self, function: str, exc: BaseException):
        """`exc` left an FMI callback: log it (unless already logged), balance pythonfmu's
        reference counts (`_fmi_boundary`) and raise FMUCallFailed (fmi2Fatal)."""
        if not isinstance(exc, FMUCallFailed):
            self._log_exception(function, exc, Fmi2Status.error)
        for referenced in (type(self), self, self.log_queue):
            _py_incref(referenced)
        raise FMUCallFailed(f"{function} failed: {exc}") from None

    def _raise_logged(self, message: str, status: Fmi2Status = Fmi2Status.error) -> None:
        self.log(message, status)
        raise FMUCallFailed(message)

    def _log_exception(self, function: str, exc: BaseException, status: Fmi2Status) -> None:
        self.log(f"{function} at t = {self._time_for_log():.9g} s: {type(exc).__name__}: {exc}", status)

    def _time_for_log(self) -> float:
        return self._start_time

    def _discard_step(self, current_time: float, step_size: float, exc: Exception) -> bool:
        """Log why the model refused the step (fmi2Discard: its state stays) and return False."""
        self.log(f"fmi2DoStep at t = {step_time_text(current_time, step_size)} s, h = {step_size!r} s discarded: "
                 f"{type(exc).__name__}: {exc}", Fmi2Status.discard)
        return False

    def _nonfinite_input_problem(self, names, time: float) -> str | None:
        """Message naming the first of the inputs `names` that holds a non-finite value, or None.

        Reads the set that `set_real` keeps: the per-step path costs one test of an
        empty set.
        """
        if not self._nonfinite_inputs:
            return None
        for name in names:
            if name in self._nonfinite_inputs:
                value = getattr(self, "_v_" + name)
                return f"input {name} = {value!r} is not finite at t = {time:.9g} s; step discarded"
        return None

    def _track_nonfinite_inputs(self, vrs, values) -> None:
        """Update the set of non-finite inputs for the values just set (parameters are not inputs)."""
        names = self._input_names
        for vr, value in zip(vrs, values):
            name = names.get(vr)
            if name is None:
                continue
            if math.isfinite(value):
                self._nonfinite_inputs.discard(name)
            else:
                self._nonfinite_inputs.add(name)

    # ------------------------------------------------------------------ FMI callbacks
    @_fmi_boundary("fmi2SetupExperiment")
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        start = float(start_time)
        if not math.isfinite(start):
            raise ValueError(f"startTime must be finite, got {start!r}")
        self._start_time = start
        self._on_parameter_change()

    @_fmi_boundary("fmi2EnterInitializationMode")
    def enter_initialization_mode(self):
        pass

    @_fmi_boundary("fmi2ExitInitializationMode")
    def exit_initialization_mode(self):
        try:
            self._initialize()
        except ValueError as exc:
            # fmu_src names the parameter and the rule; pythonfmu reports fmi2Fatal
            message = f"invalid parameters: {self._translate_message(str(exc))}"
            self._raise_logged(f"fmi2ExitInitializationMode failed: {message}", Fmi2Status.error)
        self._initialized = True

    def do_step(self, current_time: float, step_size: float) -> bool:
        """False (fmi2Discard) for a refused step; the subclass's `_do_step` decides."""
        try:  # the FMI boundary of `_fmi_boundary`, inline (once per step)
            if not self._initialized:
                self._raise_logged("fmi2DoStep called before exitInitializationMode")
            return self._do_step(float(current_time), float(step_size))
        except BaseException as exc:
            self._boundary_failure("fmi2DoStep", exc)

    @_fmi_boundary("fmi2Terminate")
    def terminate(self):
        pass

    def get_real(self, vrs):
        try:  # the FMI boundary of `_fmi_boundary`, inline (per step)
            # the per-step path: outputs straight from the list the last step filled;
            # pythonfmu's own version type-checks every variable on every call
            outputs = self._outputs
            if outputs is not None:
                index = self._output_index
                try:
                    values = [outputs[index[vr]] for vr in vrs]
                except KeyError:
                    pass  # not only outputs: the general path below
                else:
                    if None not in values:
                        return values
            getters = self._real_getters
            try:
                return [float(getters[vr]()) for vr in vrs]
            except KeyError:
                return super().get_real(vrs)  # raises pythonfmu's TypeError for a non-Real
        except BaseException as exc:
            self._boundary_failure("fmi2GetReal", exc)

    @_fmi_boundary("fmi2GetInteger")
    def get_integer(self, vrs):
        return super().get_integer(vrs)

    @_fmi_boundary("fmi2GetBoolean")
    def get_boolean(self, vrs):
        return super().get_boolean(vrs)

    @_fmi_boundary("fmi2GetString")
    def get_string(self, vrs):
        return super().get_string(vrs)

    def set_real(self, vrs, values):
        try:  # the FMI boundary of `_fmi_boundary`, inline (per step)
            attributes = self._input_attributes
            try:
                # the per-step path: inputs only, stored as their attributes (as their setters do)
                for vr, value in zip(vrs, values):
                    setattr(self, attributes[vr], float(value))
            except KeyError:
                setters = self._real_setters
                try:
                    for vr, value in zip(vrs, values):
                        setters[vr](value)
                except KeyError:
                    return super().set_real(vrs, values)  # pythonfmu's TypeError for a non-Real
            # the NaN check of the values just set; a finite value may also clear an input
            if self._nonfinite_inputs or not all(map(math.isfinite, values)):
                self._track_nonfinite_inputs(vrs, values)
            return None
        except BaseException as exc:
            self._boundary_failure("fmi2SetReal", exc)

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
        state = self._state_header()
        state.update(self._get_state())
        return state

    @_fmi_boundary("fmi2SetFMUstate")
    def _set_fmu_state(self, state: dict) -> None:
        if isinstance(state, dict) and "unreadable" in state:
            raise ValueError(f"the serialized FMU state is not readable: {state['unreadable']}")
        self._check_state_header(state)
        self._set_state(state)

    @staticmethod
    def _fmu_state_from_bytes(state: bytes) -> dict:
        # called on the class (no instance to log to): never raise here, report in setFMUstate
        try:
            return json.loads(state.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            return {"unreadable": str(exc)}

    def _do_step(self, current_time: float, step_size: float) -> bool:
        raise NotImplementedError

    def _get_state(self) -> dict:
        raise NotImplementedError

    def _set_state(self, state: dict) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ state
    def _state_header(self) -> dict:
        info = type(self).build_info or {}
        return {"model": type(self).__name__, "source_hash": info.get("source_hash", "source-tree")}

    def _check_state_header(self, state: dict) -> None:
        expected = self._state_header()
        if not isinstance(state, dict) or state.get("model") != expected["model"]:
            raise ValueError(f"FMU state is not a {expected['model']} state")
        if state.get("source_hash") != expected["source_hash"]:
            raise ValueError(
                f"FMU state comes from source version {state.get('source_hash')!r}, this FMU is "
                f"{expected['source_hash']!r}; states cannot move between versions"
            )

    # ------------------------------------------------------------------ model description
    def to_xml(self, model_options: dict | None = None) -> Element:
        root = super().to_xml(model_options or {})
        info = type(self).build_info
        tool = f"rnfc-cosim (PythonFMU {PYTHONFMU_VERSION})"
        if info is not None:
            tool = (
                f"rnfc-cosim {info['project_version']} (PythonFMU {PYTHONFMU_VERSION}), "
                f"source sha256 {info['source_hash']}"
            )
            root.set("version", info["project_version"])
        root.set("generationTool", tool)

        # FMI 2.0 schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
        units = sorted({v.unit for v in self.vars.values() if isinstance(v, UnitReal) and v.unit})
        if units:
            definitions = Element("UnitDefinitions")
            for unit in units:
                node = SubElement(definitions, "Unit", attrib={"name": unit})
                exponents = UNIT_DEFINITIONS[unit]
                if exponents:
                    SubElement(node, "BaseUnit", attrib={k: str(v) for k, v in exponents.items()})
            position = list(root).index(root.find("CoSimulation")) + 1
            root.insert(position, definitions)

        # Outputs are states, or values sampled at the start of the last step: no direct
        # feedthrough from any input, so importers see no algebraic loop.
        outputs = root.find("ModelStructure/Outputs")
        if outputs is not None:
            for unknown in outputs:
                unknown.set("dependencies", "")
        return root
