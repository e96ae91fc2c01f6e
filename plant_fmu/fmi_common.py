"""FMI boundary support shared by the two adapters (PendulumPlant, RNFCController).

This module holds no physics and no control math. It provides

* `VariableSpec` and `UnitReal`: variable declarations with units (pythonfmu 0.7.0's
  `Real` has no ``unit`` attribute);
* `ProjectSlave`: the common `Fmi2Slave` base. It sets a GUID that is stable per source
  version, checks at instantiate that the imported code is the copy bundled in this FMU,
  writes ``UnitDefinitions`` and output dependencies into the modelDescription, refuses
  changes to fixed parameters after initialisation, and turns every Python exception
  into a logged message plus an FMI status.

It imports nothing from ``fmu_src``. The build (`cosim.fmu_build`) copies it into each
FMU's uniquely named bundle package, next to the copy of ``fmu_src``, so that its
``__file__`` tells which bundle is running.

pythonfmu 0.7.0 status mapping (measured): an exception raised from any callback becomes
``fmi2Fatal``; ``do_step`` returning False becomes ``fmi2Discard``; the return value of
``exit_initialization_mode`` is ignored. There is no way to return ``fmi2Error``, so
failures that are not a discarded step return ``fmi2Fatal``. Messages queued with
`Fmi2Slave.log` reach the importer only when it instantiated with ``loggingOn=True``.
"""
from __future__ import annotations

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
from pythonfmu.variables import Boolean, Integer, Real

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
    # the unit of G = H^-1 N: (rad/s2) per N
    "rad/(N.s2)": {"rad": 1, "kg": -1, "m": -1},
}

_CAUSALITY = {name: Fmi2Causality[name] for name in ("parameter", "input", "output")}
_VARIABILITY = {name: Fmi2Variability[name] for name in ("fixed", "tunable", "continuous", "discrete")}


class FMUCallFailed(RuntimeError):
    """Raised out of a callback after its message was logged; pythonfmu reports fmi2Fatal."""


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
        self._initialized = False
        self._start_time = 0.0
        self._fixed_names: set[str] = set()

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
        bundle = Path(__file__).resolve().parent
        if bundle.parent != resources:
            # The same package name can be loaded from another folder (the FMU extracted
            # twice, or the build's staging copy). Identical source hash -> identical code.
            theirs = _bundle_hash(bundle.parent)
            if theirs != info["source_hash"]:
                raise ImportError(
                    f"{type(self).__name__}: the package {info['package']!r} already imported "
                    f"in this process comes from {bundle}, not from this FMU's resources "
                    f"{resources}, and its source hash {theirs!r} differs from this FMU's "
                    f"{info['source_hash']!r}; refusing to run another FMU's code"
                )
        if PYTHONFMU_VERSION != info["pythonfmu_version"]:
            raise ImportError(
                f"{type(self).__name__}: built with pythonfmu {info['pythonfmu_version']}, but "
                f"this process already imported pythonfmu {PYTHONFMU_VERSION} from "
                f"{Path(pythonfmu.__file__).parent} (all FMUs in a process share the name "
                "'pythonfmu'); load FMUs built with different pythonfmu versions in separate processes"
            )

    # ------------------------------------------------------------------ variables
    def _declare(self, spec: VariableSpec, *, getter: Callable, setter: Callable | None) -> None:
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

    def _declare_attribute(self, spec: VariableSpec, convert: Callable) -> None:
        """Declare a parameter or input stored as the attribute of the same FMI name."""
        name = spec.name

        def getter():
            return getattr(self, "_v_" + name)

        def setter(value):
            setattr(self, "_v_" + name, convert(value))

        self._declare(spec, getter=getter, setter=setter)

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
    def _raise_logged(self, message: str, status: Fmi2Status = Fmi2Status.error) -> None:
        self.log(message, status)
        raise FMUCallFailed(message)

    def _log_exception(self, function: str, exc: BaseException, status: Fmi2Status) -> None:
        self.log(f"{function} at t = {self._time_for_log():.17g} s: {type(exc).__name__}: {exc}", status)

    def _time_for_log(self) -> float:
        return self._start_time

    def _guarded(self, function: str, action: Callable[[], None]) -> None:
        """Run a callback; log any exception with its message, then fail (fmi2Fatal)."""
        try:
            action()
        except FMUCallFailed:
            raise
        except Exception as exc:
            self._log_exception(function, exc, Fmi2Status.error)
            raise FMUCallFailed(f"{function} failed: {exc}") from exc

    def _check_finite_inputs(self, names_values, time: float) -> str | None:
        """Message naming the first non-finite input, or None."""
        for name, value in names_values:
            if not math.isfinite(value):
                return f"input {name} = {value!r} is not finite at t = {time:.17g} s; step discarded"
        return None

    # ------------------------------------------------------------------ FMI callbacks
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        def action():
            start = float(start_time)
            if not math.isfinite(start):
                raise ValueError(f"startTime must be finite, got {start!r}")
            self._start_time = start
            self._on_parameter_change()
        self._guarded("fmi2SetupExperiment", action)

    def enter_initialization_mode(self):
        pass

    def exit_initialization_mode(self):
        def action():
            self._initialize()
            self._initialized = True
        try:
            action()
        except ValueError as exc:
            # fmu_src names the parameter and the rule; pythonfmu reports fmi2Fatal
            message = f"invalid parameters: {self._translate_message(str(exc))}"
            self._raise_logged(f"fmi2ExitInitializationMode failed: {message}", Fmi2Status.error)
        except FMUCallFailed:
            raise
        except Exception as exc:
            self._log_exception("fmi2ExitInitializationMode", exc, Fmi2Status.error)
            raise FMUCallFailed(f"fmi2ExitInitializationMode failed: {exc}") from exc

    def _translate_message(self, message: str) -> str:
        """Hook: rename fmu_src field names to FMI names in a message."""
        return message

    def _initialize(self) -> None:
        raise NotImplementedError

    def terminate(self):
        pass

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
