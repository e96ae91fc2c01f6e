"""The FMI-neutral part of the adapters' boundary: what the FMI 2.0 and the FMI 3.0 face share.

The adapters (plant_fmu/*.py, controller_fmu/rnfc_controller.py) declare their variables once,
as `VariableSpec`, and subclass ``ProjectSlave`` from a face:

* ``fmu_common.fmi_base``: the FMI 2.0 face, over pythonfmu 0.7.0 (`Fmi2Slave`);
* ``fmu_common.fmi3_base``: the FMI 3.0 face, over pythonfmu3 0.3.4 (`Fmi3Slave`).

Each face's ``ProjectSlave`` is its wrapper's base class with ``SlaveCore``'s body (`with_core`): it maps a
`VariableSpec` to the wrapper's variable class, names the FMI functions in messages
(``fmi2DoStep`` / ``fmi3DoStep``), writes its modelDescription, and carries the per-step
callbacks under the wrapper's names (``get_real`` / ``get_float64``). Everything else --
start values, inputs and outputs, the FMU state, the error semantics (a refused step is a
discard with the reason logged, a refused parameter names the rule) -- lives here, once.

This module imports neither pythonfmu nor pythonfmu3 and nothing from ``fmu_src``; the build
copies it into each FMU's bundle package next to the face.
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

__all__ = ["UNIT_DEFINITIONS", "VariableSpec", "SlaveCore", "with_core", "FMUCallFailed", "BUILD_INFO_FILE",
           "step_time_text"]

#: Name of the JSON file in each FMU's resources folder written by the build.
BUILD_INFO_FILE = "build-info.json"

#: Every unit the adapters use -> its ``BaseUnit`` exponents (SI plus rad; the same in FMI 2.0 and 3.0).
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
    # the arm and the vessel (plant_fmu/arm_plant.py, plant_fmu/vessel_plant.py)
    "m/s": {"m": 1, "s": -1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg.m": {"kg": 1, "m": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "kg/s": {"kg": 1, "s": -1},
    "kg.m/s": {"kg": 1, "m": 1, "s": -1},
    "kg.m2/s": {"kg": 1, "m": 2, "s": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}

#: the causalities a VariableSpec may have (both faces map them to their wrapper's enum)
CAUSALITIES = ("parameter", "input", "output")
#: the variabilities a VariableSpec may have
VARIABILITIES = ("fixed", "tunable", "continuous", "discrete")
#: VariableSpec kinds -> the Python type their values are stored as
CONVERTERS = {"Real": float, "Integer": int, "Boolean": bool}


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
    """Raised out of a callback after its message was logged; the wrapper reports fmi2Fatal / fmi3Fatal."""


_py_incref = ctypes.pythonapi.Py_IncRef
_py_incref.argtypes = [ctypes.py_object]
_py_incref.restype = None

# ---------------------------------------------------------------------- the launcher's boundary
# fmu_launcher/protocol.h (RnfcBoundary): in a Python host the FMI 2.0 launcher keeps the Real inputs
# the host sets and reads the outputs the last doStep left in `_outputs`, by the rules of the face's
# per-step get_real and set_real; this block tells it which value references are which.

#: the key of the launcher's offer in the thread state's dict, and the offer (RNFC_BOUNDARY_*)
BOUNDARY_KEY = "rnfc_launcher_boundary"
BOUNDARY_OFFER = 1
BOUNDARY_MAGIC = 0x524E4642
BOUNDARY_VERSION = 2
#: RNFC_VR_*: what the launcher may do with each value reference
VR_NONE, VR_REAL_INPUT, VR_REAL_OUTPUT, VR_REAL_OTHER = range(4)


class LauncherBoundary(ctypes.Structure):
    """protocol.h's RnfcBoundary, over the launcher's memory (addresses as integers)."""

    _fields_ = [("magic", ctypes.c_uint32), ("version", ctypes.c_uint32), ("vr_count", ctypes.c_uint32),
                ("attached", ctypes.c_uint32), ("kind", ctypes.c_uint64), ("output_slot", ctypes.c_uint64)]


_thread_state_dict = ctypes.pythonapi.PyThreadState_GetDict
_thread_state_dict.argtypes = []
_thread_state_dict.restype = ctypes.py_object  # a borrowed reference: see `_offer_self_to_launcher`


def _fmi_boundary(function: str):
    """Wrap a method the pythonfmu C wrapper calls: log any exception, then fail safely.

    pythonfmu 0.7.0's ``handle_py_exception`` releases its references to the slave class,
    the instance and the log queue (``cleanPyObject``) without clearing them, and the
    instance destructor releases them again: every exception that reaches the wrapper
    frees live objects one reference early, and after a few the host crashes (measured:
    a segmentation fault after 3-5 failed exitInitializationMode calls). Taking one extra
    reference to each right before the exception leaves balances that exactly; it is
    tied to pythonfmu 0.7.0, which the build pins and `_check_bundle` verifies. pythonfmu3 0.3.4's
    ``handle_py_exception`` has the same defect (its ``cleanPyObject`` releases the class, the
    instance and the queue that ``_get_log_queue`` returned, and its destructor again), so the
    FMI 3.0 face balances it the same way.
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
        A key of the slave's `ProjectSlave.unit_definitions` (Real only; checked when declared).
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
        if self.causality not in CAUSALITIES:
            raise ValueError(f"causality of {self.name!r} must be one of {CAUSALITIES}")
        if self.unit is not None and (self.kind != "Real" or not isinstance(self.unit, str) or not self.unit):
            raise ValueError(f"unit of {self.name!r} must be a unit name of a Real, got {self.unit!r}")

    @property
    def effective_variability(self) -> str:
        if self.variability is not None:
            return self.variability
        if self.causality == "parameter":
            return "fixed"
        return "continuous" if self.kind == "Real" else "discrete"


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


def _reset_wrapper_state_at_exit(resources: Path, model_identifier: str, platform: str = "linux64") -> None:
    import atexit
    import sys

    if not sys.platform.startswith("linux"):
        return  # Windows runs the reset from DllMain at DLL_PROCESS_DETACH, in order
    library = str(resources.parent / "binaries" / platform / f"{model_identifier}.so")
    if library not in _LIBRARIES_RESET_AT_EXIT and Path(library).is_file():
        _LIBRARIES_RESET_AT_EXIT.add(library)
        atexit.register(_reset_wrapper_state, library)


def _bundle_hash(resources: Path) -> str | None:
    try:
        return json.loads((resources / BUILD_INFO_FILE).read_text(encoding="utf-8"))["source_hash"]
    except (OSError, ValueError, KeyError):
        return None



class SlaveCore:
    """The FMI-neutral body of each face's ``ProjectSlave`` (a mixin: the face adds the wrapper's base).

    Class attributes a subclass sets
    --------------------------------
    build_info : dict or None
        Written into the generated adapter by the build (keys ``source_hash``, ``guid``,
        ``project_version``, ``pythonfmu_version``, ``package``, ``module``); None when the
        adapter runs from the source tree.
    unit_definitions : dict
        Every unit the slave's variables use -> its BaseUnit exponents (``{}`` or None:
        a unit written without a BaseUnit); default `UNIT_DEFINITIONS`. A controller built
        from a design file brings the units of its design.

    Class attributes the face sets
    ------------------------------
    fmi_prefix : str
        ``"fmi2"`` or ``"fmi3"``: the prefix of the FMI function names in messages.
    status : enum
        The wrapper's status enum (``ok``, ``warning``, ``discard``, ``error``, ``fatal``).
    binary_platform : str
        The FMU's binaries folder of the linux launcher (``linux64``, ``x86_64-linux``).
    """

    build_info: dict | None = None
    unit_definitions: dict[str, dict[str, int] | None] = UNIT_DEFINITIONS
    fmi_prefix = "fmi?"
    status = None
    binary_platform = "linux64"

    def _init_core(self) -> None:
        """Set the identity and the tables; the face calls it right after its wrapper's __init__."""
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
            _reset_wrapper_state_at_exit(Path(self.resources).resolve(), type(self).__name__,
                                         type(self).binary_platform)
        self._initialized = False
        self._start_time = 0.0
        self._fixed_names: set[str] = set()
        # value reference -> getter/setter of each Real, for the per-step get/set of reals
        self._real_getters: dict[int, Callable] = {}
        self._real_setters: dict[int, Callable] = {}
        # value reference -> position in self._outputs, and -> name for the inputs
        self._output_index: dict[int, int] = {}
        self._input_names: dict[int, str] = {}
        # value reference -> attribute of each Real input (the per-step set path)
        self._input_attributes: dict[int, str] = {}
        # inputs that hold a non-finite value: kept up to date by the set of reals, which
        # checks only the values just set, so that a doStep needs no check of its own
        self._nonfinite_inputs: set[str] = set()
        # value reference -> unit of each declared variable (None: none), for UnitDefinitions
        self._declared_units: dict[int, str | None] = {}

    # ------------------------------------------------------------------ identity
    def _wrapper_identity(self) -> tuple[str, str, str]:
        """(package name, version, folder) of the wrapper package running; the face defines it."""
        raise NotImplementedError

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
        package, version, folder = self._wrapper_identity()
        if version != info["pythonfmu_version"]:
            raise ImportError(
                f"{type(self).__name__}: built with {package} {info['pythonfmu_version']}, but "
                f"this process already imported {package} {version} from {folder} "
                f"(all FMUs in a process share the name '{package}'); load FMUs built with "
                f"different {package} versions in separate processes"
            )

    def _forget_duplicate_path_entries(self) -> None:
        """pythonfmu 0.7.0 and pythonfmu3 0.3.4 prepend the resources folder to sys.path on every
        instantiate; keep one entry so that 200 instantiate/free cycles do not grow sys.path by 200."""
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

    # ------------------------------------------------------------------ the launcher's boundary
    def _offer_self_to_launcher(self) -> None:
        """Answer the launcher's offer of its boundary, if this thread carries one (fmu_launcher/protocol.h).

        The FMI 2.0 launcher, in a Python host, puts `BOUNDARY_OFFER` in the calling thread's
        state dict right before pythonfmu's fmi2Instantiate, which constructs this slave in the
        same thread; the slave puts itself there in its place, and the launcher takes it back out
        when the instantiate returns. Nothing else is looked up: two FMUs that bundle the same
        module names each reach their own launcher. Without the offer (the worker process, another
        host, the FMI 3.0 face) this does nothing.
        """
        try:
            states = _thread_state_dict()
        except ValueError:  # no thread state dict
            return
        _py_incref(states)  # ctypes takes the borrowed dict as a new reference
        offer = states.get(BOUNDARY_KEY)
        if type(offer) is int and offer == BOUNDARY_OFFER:
            states[BOUNDARY_KEY] = self

    def _launcher_vr_count(self) -> int:
        """The launcher sizes its boundary by this: value references are 0 .. count - 1."""
        return max(self.vars, default=-1) + 1

    def _attach_launcher_boundary(self, address: int) -> bool:
        """Fill the launcher's block at `address`: the kind of each value reference and the position
        of each output in `_outputs`.

        Real inputs are `VR_REAL_INPUT` (the launcher buffers their sets and stores them as their
        attributes before the next doStep, `_launcher_input_attribute`); Real outputs are
        `VR_REAL_OUTPUT` (no direct feedthrough: the launcher reads them from `_outputs`); other
        Reals `VR_REAL_OTHER` (forwarded).
        """
        boundary = LauncherBoundary.from_address(address)
        count = boundary.vr_count
        if boundary.magic != BOUNDARY_MAGIC or boundary.version != BOUNDARY_VERSION or \
                count < self._launcher_vr_count():
            return False
        kind = (ctypes.c_ubyte * count).from_address(boundary.kind)
        slot = (ctypes.c_uint32 * count).from_address(boundary.output_slot)
        for vr in self._real_getters:
            kind[vr] = (VR_REAL_INPUT if vr in self._input_attributes
                        else VR_REAL_OUTPUT if vr in self._output_index else VR_REAL_OTHER)
        for vr, index in self._output_index.items():
            slot[vr] = index
        boundary.attached = 1
        return True

    def _launcher_fill_outputs(self) -> bool:
        """The launcher's get of outputs (launcher.c, outputs_from_slave) found some of the last step's
        outputs not computed yet (computed when first read): fill them, as `_get_reals` does. False
        when that fails: the get then takes pythonfmu's path, which reports why."""
        try:
            outputs = self._outputs
            if outputs is None:
                return False
            self._fill_derived_outputs(outputs)
            return True
        except Exception:
            return False

    def _launcher_input_attribute(self, vr: int) -> str:
        """The attribute the Real input `vr` is stored as (set_real's per-step path)."""
        return self._input_attributes[vr]

    # ------------------------------------------------------------------ variables
    def _new_variable(self, spec: VariableSpec, *, getter: Callable, setter: Callable | None):
        """The wrapper's variable object of `spec` (not registered yet); the face defines it."""
        raise NotImplementedError

    def _declare(self, spec: VariableSpec, *, getter: Callable, setter: Callable | None):
        """Register the variable of `spec` with its getter and setter; return it."""
        if spec.unit is not None and spec.unit not in type(self).unit_definitions:
            raise ValueError(f"unit of {spec.name!r} must be one of the slave's unit definitions, got {spec.unit!r}")
        variable = self._new_variable(spec, getter=getter, setter=setter)
        if setter is None:
            # the wrapper would otherwise add a setattr setter for any attribute of that name
            variable.setter = self._refuse_output(spec.name)
        if spec.causality == "parameter" and spec.effective_variability == "fixed":
            self._fixed_names.add(spec.name)
            variable.setter = self._guard_fixed(spec.name, setter)
        self.register_variable(variable, nested=False)
        self._declared_units[variable.value_reference] = spec.unit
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
            self._declare_attribute(spec, CONVERTERS[spec.kind])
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

    def _declare_attribute(self, spec: VariableSpec, convert: Callable):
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
        """`exc` left an FMI callback: log it (unless already logged), balance the wrapper's
        reference counts (`_fmi_boundary`) and raise FMUCallFailed (fmi2Fatal / fmi3Fatal)."""
        if not isinstance(exc, FMUCallFailed):
            self._log_exception(function, exc, self.status.error)
        for referenced in (type(self), self, self.log_queue):
            _py_incref(referenced)
        raise FMUCallFailed(f"{function} failed: {exc}") from None

    def _raise_logged(self, message: str, status=None) -> None:
        self.log(message, self.status.error if status is None else status)
        raise FMUCallFailed(message)

    def _log_exception(self, function: str, exc: BaseException, status) -> None:
        self.log(f"{function} at t = {self._time_for_log():.9g} s: {type(exc).__name__}: {exc}", status)

    def _time_for_log(self) -> float:
        return self._start_time

    def _step_text(self, current_time: float, step_size: float) -> str:
        """``fmi2DoStep at t = 0.06 s, h = 0.0005 s`` (``fmi3DoStep`` in the FMI 3.0 face): how
        messages about a step begin."""
        return f"{self.fmi_prefix}DoStep at t = {step_time_text(current_time, step_size)} s, h = {step_size!r} s"

    def _discard_step(self, current_time: float, step_size: float, exc: Exception) -> bool:
        """Log why the model refused the step (a discard: its state stays) and return False."""
        self.log(f"{self._step_text(current_time, step_size)} discarded: {type(exc).__name__}: {exc}",
                 self.status.discard)
        return False

    def _nonfinite_input_problem(self, names, time: float) -> str | None:
        """Message naming the first of the inputs `names` that holds a non-finite value, or None.

        Reads the set that the set of reals keeps: the per-step path costs one test of an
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

    # ------------------------------------------------------------------ the FMI calls' bodies
    # The per-step Real get and set of both faces, with their FMI boundary inline (a face binds
    # them under its wrapper's names, so a call costs no extra frame): `_real_calls` names the
    # FMI functions in messages; `_other_reals_get` / `_other_reals_set` take what is no Real to
    # the wrapper's own methods, which raise its TypeError for a variable of another type.
    _real_calls = ("fmi2GetReal", "fmi2SetReal")

    def _get_reals(self, vrs):
        """fmi2GetReal / fmi3GetFloat64.

        The per-step path: computed outputs straight from the list the last step filled (the
        wrapper's own version type-checks every variable on every call). In a Python host the
        launcher serves this path itself, by the same rule (launcher.c, outputs_from_slave):
        keep the two alike.
        """
        try:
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
                    # outputs computed when first read: filled as their getters fill them, all at once
                    self._fill_derived_outputs(outputs)
                    values = [outputs[index[vr]] for vr in vrs]
                    if None not in values:
                        return values
            getters = self._real_getters
            try:
                return [float(getters[vr]()) for vr in vrs]
            except KeyError:
                return self._other_reals_get(vrs)
        except BaseException as exc:
            self._boundary_failure(self._real_calls[0], exc)

    def _set_reals(self, vrs, values):
        """fmi2SetReal / fmi3SetFloat64."""
        try:
            attributes = self._input_attributes
            try:
                # the per-step path: inputs only, stored as their attributes (as their setters do);
                # in a Python host the launcher stores finite inputs itself before a doStep
                # when no input is non-finite (launcher.c, inputs_to_slave): keep the two alike
                for vr, value in zip(vrs, values):
                    setattr(self, attributes[vr], float(value))
            except KeyError:
                setters = self._real_setters
                try:
                    for vr, value in zip(vrs, values):
                        setters[vr](value)
                except KeyError:
                    return self._other_reals_set(vrs, values)
            # the NaN check of the values just set; a finite value may also clear an input
            if self._nonfinite_inputs or not all(map(math.isfinite, values)):
                self._track_nonfinite_inputs(vrs, values)
            return None
        except BaseException as exc:
            self._boundary_failure(self._real_calls[1], exc)

    def _set_start_time(self, start_time) -> None:
        start = float(start_time)
        if not math.isfinite(start):
            raise ValueError(f"startTime must be finite, got {start!r}")
        self._start_time = start
        self._on_parameter_change()

    def _exit_initialization(self) -> None:
        try:
            self._initialize()
        except ValueError as exc:
            # fmu_src names the parameter and the rule; the wrapper reports a fatal status
            message = f"invalid parameters: {self._translate_message(str(exc))}"
            self._raise_logged(f"{self.fmi_prefix}ExitInitializationMode failed: {message}", self.status.error)
        self._initialized = True

    def _fmu_state(self) -> dict:
        state = self._state_header()
        state.update(self._get_state())
        return state

    def _restore_fmu_state(self, state: dict) -> None:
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
    def _used_units(self) -> list[str]:
        """The units the declared Real variables use, sorted."""
        return sorted({unit for unit in self._declared_units.values() if unit})

    def _unit_definitions_element(self):
        """``<UnitDefinitions>`` of the used units (None without any), the same in FMI 2.0 and 3.0."""
        from xml.etree.ElementTree import Element, SubElement

        units = self._used_units()
        if not units:
            return None
        definitions = Element("UnitDefinitions")
        for unit in units:
            node = SubElement(definitions, "Unit", attrib={"name": unit})
            # the slave's own units, then the project's (the FMI 3.0 face's `time` is in s)
            exponents = type(self).unit_definitions.get(unit, UNIT_DEFINITIONS.get(unit))
            if exponents:
                SubElement(node, "BaseUnit", attrib={k: str(v) for k, v in exponents.items()})
        return definitions

    def _generation_tool(self, wrapper: str) -> str:
        info = type(self).build_info
        if info is None:
            return f"rnfc-cosim ({wrapper})"
        return f"rnfc-cosim {info['project_version']} ({wrapper}), source sha256 {info['source_hash']}"


#: what `with_core` leaves on SlaveCore: the class's own bookkeeping, not its body
_NOT_COPIED = frozenset({"__dict__", "__weakref__", "__module__", "__qualname__", "__doc__"})


def with_core(face: type) -> type:
    """Class decorator: give a face's ``ProjectSlave`` the body of `SlaveCore`, not a base class.

    pythonfmu 0.7.0's C wrapper leaks two objects per class of the slave's MRO at every
    fmi2Instantiate (findClass: a repr and a name string each; docs/loading-and-limits.md).
    A mixin base would add one class, and 2 blocks, to every instantiate of every FMU. So the
    core's methods and class attributes are copied into the face's class, except those the
    face defines itself, which win as they would over a base: the MRO stays
    [adapter, ProjectSlave, Fmi2Slave, ABC, object]. SlaveCore uses no zero-argument
    super(), so its methods work unchanged in the face's class.
    """
    for name, value in vars(SlaveCore).items():
        if name not in _NOT_COPIED and name not in vars(face):
            setattr(face, name, value)
    return face
