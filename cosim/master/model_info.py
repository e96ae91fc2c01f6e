"""The system description: which FMUs, how they are connected, and how time advances.

This module is plain data.  It parses a TOML configuration, reads each FMU's
``modelDescription.xml``, resolves ``instance.variable`` names to value
references and checks every rule, so that an execution built from a
:class:`SystemDescription` never meets a bad name or a bad setting.  Nothing
here instantiates an FMU.

Rules are checked by ``validate_*`` functions that return a list of problems
and by :meth:`SystemDescription.check`, which raises the first one as a
:class:`~cosim.errors.ConfigError` naming the source file, the key and the rule.
"""
from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib
import math
import os
import sys
import tempfile
import zipfile
from xml.etree import ElementTree
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from .errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = [
    "ALGORITHMS", "VariableInfo", "ModelInfo", "InstanceSpec", "Connection",
    "SystemDescription", "load_system", "system_from_dict", "read_model_info",
    "model_info_from_slave_class", "parse_value",
]

#: the coupling algorithms the master implements
ALGORITHMS = ("jacobi", "gauss-seidel")

#: FMI 2.0 types the master can exchange and record (String can only be set as a start value)
NUMERIC_TYPES = ("Real", "Integer", "Boolean", "Enumeration")

#: relative tolerance for "is a multiple of h" (floating-point input such as 0.1 / 0.0005)
MULTIPLE_RTOL = 1e-9

_TOP_KEYS = ("experiment", "instances", "connections", "output")
_EXPERIMENT_KEYS = ("start_time", "stop_time", "step_size", "output_interval", "algorithm",
                    "order", "init_max_iterations", "tolerance")
_INSTANCE_KEYS = ("fmu", "python", "step_multiple", "parameters")
_CONNECTION_KEYS = ("from", "to")
_OUTPUT_KEYS = ("variables",)


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest choice, or an empty string."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


# ----------------------------------------------------------------------------------------
# model information (what one FMU offers)
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VariableInfo:
    """One scalar variable of an FMU's modelDescription.

    Parameters
    ----------
    name : str
        The variable's name in the modelDescription.
    value_reference : int
        Its FMI value reference.
    type : str
        ``"Real"``, ``"Integer"``, ``"Boolean"``, ``"String"`` or ``"Enumeration"``.
    causality : str
        FMI causality (``input``, ``output``, ``parameter``, ``local``, ...).
    variability : str
        FMI variability (``continuous``, ``discrete``, ``fixed``, ``tunable``, ``constant``).
    start : str or None
        The start value as written in the XML, if any.
    unit : str or None
        The unit, if declared.
    """

    name: str
    value_reference: int
    type: str
    causality: str
    variability: str
    start: str | None = None
    unit: str | None = None

    @property
    def settable(self) -> bool:
        """Whether a start value may be set before initialisation (FMI 2.0 sec. 3.2.3)."""
        return self.causality in ("parameter", "input") and self.variability != "constant"


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """What the master needs to know about one FMU (or in-process slave class).

    Parameters
    ----------
    model_name : str
    model_identifier : str
        The co-simulation model identifier (name of the shared library).
    guid : str
    fmi_version : str
    can_handle_variable_step : bool
        ``canHandleVariableCommunicationStepSize``.
    variables : tuple of VariableInfo
        Every scalar variable, in modelDescription order.
    sha256 : str or None
        Hash of the FMU file (None for an in-process slave).
    generation_tool : str or None
    """

    model_name: str
    model_identifier: str
    guid: str
    fmi_version: str
    can_handle_variable_step: bool
    variables: tuple[VariableInfo, ...]
    sha256: str | None = None
    generation_tool: str | None = None
    _by_name: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_by_name", {v.name: v for v in self.variables})

    def variable(self, name: str) -> VariableInfo | None:
        """The variable called `name`, or None."""
        return self._by_name.get(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def with_causality(self, causality: str) -> tuple[VariableInfo, ...]:
        return tuple(v for v in self.variables if v.causality == causality)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _model_info_from_fmpy(md, *, sha256: str | None) -> ModelInfo:
    variables = tuple(
        VariableInfo(name=v.name, value_reference=int(v.valueReference), type=v.type,
                     causality=v.causality or "local", variability=v.variability or "continuous",
                     start=None if v.start is None else str(v.start), unit=v.unit)
        for v in md.modelVariables
    )
    cs = md.coSimulation
    return ModelInfo(
        model_name=md.modelName, model_identifier=cs.modelIdentifier if cs else "",
        guid=md.guid or "", fmi_version=md.fmiVersion,
        can_handle_variable_step=bool(cs.canHandleVariableCommunicationStepSize) if cs else False,
        variables=variables, sha256=sha256, generation_tool=md.generationTool)


_MODEL_INFO_CACHE: dict[tuple[str, int, int], ModelInfo] = {}


def read_model_info(path: Path, *, source: str | None = None, key: str | None = None) -> ModelInfo:
    """Read and check an FMU's model description.

    Raises
    ------
    ConfigError
        If the file is missing, is not an FMU, is not FMI 2.0 or does not support
        co-simulation.
    """
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"FMU file '{path}' does not exist", source=source, key=key)
    stat = path.stat()
    cache_key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    cached = _MODEL_INFO_CACHE.get(cache_key)
    if cached is not None:
        return cached
    if not zipfile.is_zipfile(path):
        raise ConfigError(f"'{path}' is not an FMU (not a ZIP archive)", source=source, key=key)
    with zipfile.ZipFile(path) as archive:
        if "modelDescription.xml" not in archive.namelist():
            raise ConfigError(f"'{path}' is not an FMU (no modelDescription.xml)",
                              source=source, key=key)
        try:
            root = ElementTree.fromstring(archive.read("modelDescription.xml"))
        except ElementTree.ParseError as exc:
            raise ConfigError(f"'{path}' is not an FMU (modelDescription.xml: {exc})",
                              source=source, key=key) from None
    version = root.get("fmiVersion")
    if version != "2.0":
        raise ConfigError(f"'{path}' is an FMI {version} FMU; the master needs FMI 2.0",
                          source=source, key=key)
    if root.find("CoSimulation") is None:
        raise ConfigError(f"'{path}' does not support co-simulation (model exchange only); "
                          "the master needs an FMI 2.0 co-simulation FMU", source=source, key=key)
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises plain Exception for many malformed files
        raise ConfigError(f"'{path}' is not a readable FMU: {exc}", source=source, key=key) from exc
    if md.fmiVersion != "2.0":
        raise ConfigError(f"'{path}' is an FMI {md.fmiVersion} FMU; the master needs FMI 2.0",
                          source=source, key=key)
    if md.coSimulation is None:
        raise ConfigError(f"'{path}' does not support co-simulation (model exchange only); "
                          "the master needs an FMI 2.0 co-simulation FMU", source=source, key=key)
    info = _model_info_from_fmpy(md, sha256=_file_sha256(path))
    _MODEL_INFO_CACHE[cache_key] = info
    return info


def model_info_from_slave_class(slave_class: type) -> ModelInfo:
    """Model information of a pythonfmu ``Fmi2Slave`` subclass run in-process.

    The class is instantiated once (as pythonfmu's builder does) to read its variables.
    """
    from xml.etree.ElementTree import tostring
    from fmpy import read_model_description

    probe = slave_class(instance_name="model_info_probe")
    xml = tostring(probe.to_xml())
    with tempfile.TemporaryDirectory(prefix="cosim-md-") as tmp:
        xml_path = os.path.join(tmp, "modelDescription.xml")
        with open(xml_path, "wb") as stream:
            stream.write(xml)
        md = read_model_description(xml_path, validate=False)
    return _model_info_from_fmpy(md, sha256=None)


def _import_slave_class(spec: str, *, source: str | None, key: str) -> type:
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name:
        raise ConfigError(f"'{spec}' is not of the form 'module:ClassName'", source=source, key=key)
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"cannot import module '{module_name}': {exc}", source=source, key=key) from exc
    try:
        return getattr(module, class_name)
    except AttributeError:
        raise ConfigError(f"module '{module_name}' has no class '{class_name}'"
                          + _did_you_mean(class_name, dir(module)), source=source, key=key) from None


# ----------------------------------------------------------------------------------------
# value parsing
# ----------------------------------------------------------------------------------------

def parse_value(text: str, var_type: str) -> bool | int | float | str:
    """Parse a command-line value for a variable of FMI type `var_type`.

    Raises
    ------
    ValueError
        If `text` is not a literal of that type.
    """
    stripped = text.strip()
    if var_type == "Real":
        value = float(stripped)
        return value
    if var_type in ("Integer", "Enumeration"):
        return int(stripped)
    if var_type == "Boolean":
        lowered = stripped.lower()
        if lowered in ("true", "1", "yes", "on"):
            return True
        if lowered in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"'{text}' is not a Boolean (true/false/1/0)")
    return text


def _coerce_start(value: Any, var: VariableInfo) -> bool | int | float | str:
    """Check a configured start value against the variable's type; return it typed."""
    if var.type == "Real":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"a Real needs a number, got {value!r}")
        return float(value)
    if var.type in ("Integer", "Enumeration"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"an {var.type} needs an integer, got {value!r}")
        return int(value)
    if var.type == "Boolean":
        if not isinstance(value, bool):
            raise ValueError(f"a Boolean needs true or false, got {value!r}")
        return value
    if not isinstance(value, str):
        raise ValueError(f"a String needs a string, got {value!r}")
    return value


# ----------------------------------------------------------------------------------------
# the description
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class InstanceSpec:
    """One FMU instance in the system.

    Parameters
    ----------
    name : str
        The instance name (``plant``); names are ``instance.variable``.
    model : ModelInfo
        What the FMU offers.
    fmu : Path or None
        Absolute path of the FMU file, or None for an in-process slave.
    slave_class : type or None
        A pythonfmu ``Fmi2Slave`` subclass run in-process (instead of `fmu`).
    step_multiple : int
        The instance steps every `step_multiple` base steps, with step size ``step_multiple * h``.
    parameters : tuple of (str, value)
        Start values set in initialisation mode, in order.
    python : str or None
        The ``module:Class`` spelling of `slave_class`, when it came from a file.
    """

    name: str
    model: ModelInfo
    fmu: Path | None = None
    slave_class: type | None = None
    step_multiple: int = 1
    parameters: tuple[tuple[str, Any], ...] = ()
    python: str | None = None


@dataclass(frozen=True)
class Connection:
    """A connection from ``source`` (an output) to ``target`` (an input), both ``instance.variable``."""

    source: str
    target: str

    @property
    def source_instance(self) -> str:
        return self.source.split(".", 1)[0]

    @property
    def source_variable(self) -> str:
        return self.source.split(".", 1)[1]

    @property
    def target_instance(self) -> str:
        return self.target.split(".", 1)[0]

    @property
    def target_variable(self) -> str:
        return self.target.split(".", 1)[1]


@dataclass(frozen=True)
class SystemDescription:
    """A validated co-simulation set-up.  Build with :func:`load_system` or :func:`system_from_dict`.

    Parameters
    ----------
    instances : tuple of InstanceSpec
        In configuration order (which also breaks ties when an order is derived).
    connections : tuple of Connection
    step_size : float
        The base communication step h (s), > 0.
    stop_time : float
        End of the run (s), > start_time.  If ``stop_time - start_time`` is not a multiple
        of h (or of an instance's macro step), the last step is shortened; that needs
        ``canHandleVariableCommunicationStepSize``.
    start_time : float
        Start of the run (s).
    output_interval : float or None
        Recording interval (s), a multiple of h; None means h.
    algorithm : {"jacobi", "gauss-seidel"}
    order : tuple of str or None
        Gauss-Seidel (and initialisation) order; None derives one from the connections.
    record : tuple of str or None
        Recorded ``instance.variable`` names; None records every numeric output.
    init_max_iterations : int
        Bound on the sweeps that propagate outputs to inputs during initialisation.
    tolerance : float or None
        Passed to ``fmi2SetupExperiment`` when given.
    source : str or None
        Where the description came from (a file path), for messages.
    """

    instances: tuple[InstanceSpec, ...]
    connections: tuple[Connection, ...]
    step_size: float
    stop_time: float
    start_time: float = 0.0
    output_interval: float | None = None
    algorithm: str = "jacobi"
    order: tuple[str, ...] | None = None
    record: tuple[str, ...] | None = None
    init_max_iterations: int = 20
    tolerance: float | None = None
    source: str | None = None

    def __post_init__(self):
        self.check()

    # -- checks -------------------------------------------------------------------------
    def validate(self) -> list[ConfigError]:
        """Every rule this description breaks, as ConfigErrors (empty when valid)."""
        return (validate_experiment(self) + validate_instances(self)
                + validate_connections(self) + validate_record(self))

    def check(self) -> None:
        """Raise the first problem found by :meth:`validate`."""
        problems = self.validate()
        if problems:
            raise problems[0]

    # -- derived facts -----------------------------------------------------------------
    def instance(self, name: str) -> InstanceSpec:
        """The instance called `name` (KeyError naming the alternatives otherwise)."""
        for spec in self.instances:
            if spec.name == name:
                return spec
        raise KeyError(f"no instance '{name}'" + _did_you_mean(name, self.instance_names))

    @property
    def instance_names(self) -> tuple[str, ...]:
        return tuple(spec.name for spec in self.instances)

    @property
    def effective_output_interval(self) -> float:
        return self.step_size if self.output_interval is None else self.output_interval

    @property
    def output_every(self) -> int:
        """The output interval in base steps."""
        return max(1, round(self.effective_output_interval / self.step_size))

    @property
    def base_step_count(self) -> int:
        """Number of base steps K; the last one is shortened when the span is not a multiple of h."""
        count, _ = _multiple_of(self.stop_time - self.start_time, self.step_size)
        return count

    @property
    def shortened_last_step(self) -> bool:
        return not _multiple_of(self.stop_time - self.start_time, self.step_size)[1]

    def resolved_order(self) -> tuple[str, ...]:
        """The stepping order for Gauss-Seidel and the initialisation sweeps.

        The configured ``order`` if there is one.  Otherwise a topological order of the
        instance graph (an edge per connection, source before target); when every
        remaining instance waits on another (a cycle), the first remaining instance in
        configuration order goes next.
        """
        if self.order is not None:
            return self.order
        names = list(self.instance_names)
        waiting_on = {name: set() for name in names}
        for connection in self.connections:
            if connection.source_instance != connection.target_instance:
                waiting_on[connection.target_instance].add(connection.source_instance)
        order: list[str] = []
        remaining = list(names)
        while remaining:
            ready = [name for name in remaining if not (waiting_on[name] & set(remaining))]
            chosen = ready[0] if ready else remaining[0]
            order.append(chosen)
            remaining.remove(chosen)
        return tuple(order)

    def recorded_variables(self) -> tuple[str, ...]:
        """The recorded ``instance.variable`` names, in column order."""
        if self.record is not None:
            return self.record
        return tuple(f"{spec.name}.{v.name}" for spec in self.instances
                     for v in spec.model.with_causality("output") if v.type in NUMERIC_TYPES)

    def variable(self, qualified_name: str) -> VariableInfo:
        """The VariableInfo of ``instance.variable`` (KeyError if unknown)."""
        instance_name, _, variable_name = qualified_name.partition(".")
        var = self.instance(instance_name).model.variable(variable_name)
        if var is None:
            raise KeyError(qualified_name)
        return var

    # -- changing without files -----------------------------------------------------------
    def replace(self, **changes) -> "SystemDescription":
        """A copy with fields changed (``step_size``, ``stop_time``, ``algorithm``, ...), re-validated.

        Examples
        --------
        >>> faster = system.replace(step_size=1e-3, algorithm="jacobi")  # doctest: +SKIP
        """
        unknown = [name for name in changes if name not in _REPLACEABLE]
        if unknown:
            raise ConfigError(f"cannot replace '{unknown[0]}'; replaceable fields: "
                              + ", ".join(_REPLACEABLE) + _did_you_mean(unknown[0], _REPLACEABLE),
                              source=self.source, key=unknown[0])
        if "order" in changes and changes["order"] is not None:
            changes["order"] = tuple(changes["order"])
        if "record" in changes and changes["record"] is not None:
            changes["record"] = tuple(changes["record"])
        return dataclasses.replace(self, **changes)

    def with_parameters(self, values: Mapping[str, Any], *,
                        key: str = "parameters") -> "SystemDescription":
        """A copy with start values set, e.g. ``{"controller.rho": 0.08}``.

        Strings are parsed by the variable's type (as ``--set`` does); other values must
        already have the right type.  Later values override earlier ones for the same name.

        Raises
        ------
        ConfigError
            For an unknown instance or variable (with a "did you mean"), a variable that
            cannot be set, or a value of the wrong type.
        """
        updated = {spec.name: dict(spec.parameters) for spec in self.instances}
        for qualified_name, value in values.items():
            here = f"{key}.{qualified_name}"
            var = _resolve_name(self, qualified_name, source=self.source, key=here)
            if not var.settable:
                raise ConfigError(
                    f"'{qualified_name}' has causality '{var.causality}' and variability "
                    f"'{var.variability}'; only parameters and inputs (not constants) take "
                    "start values", source=self.source, key=here)
            try:
                typed = parse_value(value, var.type) if isinstance(value, str) else _coerce_start(value, var)
            except ValueError as exc:
                raise ConfigError(f"value {value!r} for '{qualified_name}' does not parse as "
                                  f"{var.type}: {exc}", source=self.source, key=here) from None
            updated[qualified_name.split(".", 1)[0]][var.name] = typed
        instances = tuple(dataclasses.replace(spec, parameters=tuple(updated[spec.name].items()))
                          for spec in self.instances)
        return dataclasses.replace(self, instances=instances)

    def with_fmu(self, instance: str, path: str | os.PathLike) -> "SystemDescription":
        """A copy in which `instance` runs the FMU at `path` (model description re-read).

        Useful when the FMUs were built somewhere else than the configuration says.
        """
        spec = self.instance(instance)
        fmu = Path(path).resolve()
        model = read_model_info(fmu, source=self.source, key=f"instances.{instance}.fmu")
        changed = dataclasses.replace(spec, fmu=fmu, model=model, slave_class=None, python=None)
        return dataclasses.replace(self, instances=tuple(changed if s.name == instance else s
                                                         for s in self.instances))

    def parameter_values(self) -> dict[str, Any]:
        """All configured start values as ``{"instance.variable": value}``."""
        return {f"{spec.name}.{name}": value for spec in self.instances
                for name, value in spec.parameters}

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as JSON-safe data (same layout as the TOML file)."""
        instances = {}
        for spec in self.instances:
            entry: dict[str, Any] = {}
            if spec.fmu is not None:
                entry["fmu"] = str(spec.fmu)
            else:
                entry["python"] = spec.python or f"{spec.slave_class.__module__}:{spec.slave_class.__qualname__}"
            entry["step_multiple"] = spec.step_multiple
            entry["parameters"] = dict(spec.parameters)
            instances[spec.name] = entry
        experiment = {
            "start_time": self.start_time, "stop_time": self.stop_time,
            "step_size": self.step_size, "output_interval": self.effective_output_interval,
            "algorithm": self.algorithm, "order": list(self.resolved_order()),
            "init_max_iterations": self.init_max_iterations,
        }
        if self.tolerance is not None:
            experiment["tolerance"] = self.tolerance
        return {
            "experiment": experiment,
            "instances": instances,
            "connections": [{"from": c.source, "to": c.target} for c in self.connections],
            "output": {"variables": list(self.recorded_variables())},
        }


_REPLACEABLE = ("step_size", "stop_time", "start_time", "output_interval", "algorithm", "order",
                "record", "init_max_iterations", "tolerance", "connections", "instances")


def _multiple_of(span: float, step: float) -> tuple[int, bool]:
    """(number of steps of size `step` that cover `span`, whether they fit exactly)."""
    ratio = span / step
    nearest = round(ratio)
    if nearest >= 1 and abs(ratio - nearest) <= MULTIPLE_RTOL * max(1.0, abs(ratio)):
        return int(nearest), True
    return max(1, math.ceil(ratio)), False


def _resolve_name(system: SystemDescription, qualified_name: str, *, source: str | None,
                  key: str) -> VariableInfo:
    """The variable named ``instance.variable``, or a ConfigError with a "did you mean"."""
    if not isinstance(qualified_name, str) or "." not in qualified_name:
        raise ConfigError(f"'{qualified_name}' is not of the form 'instance.variable'",
                          source=source, key=key)
    instance_name, variable_name = qualified_name.split(".", 1)
    names = system.instance_names
    if instance_name not in names:
        raise ConfigError(f"unknown instance '{instance_name}' in '{qualified_name}'"
                          + _did_you_mean(instance_name, names), source=source, key=key)
    model = system.instance(instance_name).model
    var = model.variable(variable_name)
    if var is None:
        raise ConfigError(f"instance '{instance_name}' has no variable '{variable_name}'"
                          + _did_you_mean(variable_name, model.names), source=source, key=key)
    return var


def validate_experiment(system: SystemDescription) -> list[ConfigError]:
    """Problems with times, step sizes, the algorithm and the order."""
    src = system.source
    problems = []

    def number(value) -> bool:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

    if not number(system.step_size) or system.step_size <= 0:
        problems.append(ConfigError(f"step_size must be a positive number of seconds, got "
                                    f"{system.step_size!r}", source=src, key="experiment.step_size"))
    if not number(system.start_time):
        problems.append(ConfigError(f"start_time must be a finite number, got {system.start_time!r}",
                                    source=src, key="experiment.start_time"))
    if not number(system.stop_time) or (number(system.start_time)
                                        and system.stop_time <= system.start_time):
        problems.append(ConfigError(f"stop_time must be after start_time ({system.start_time!r} s), "
                                    f"got {system.stop_time!r}", source=src, key="experiment.stop_time"))
    if problems:
        return problems
    if system.output_interval is not None:
        if not number(system.output_interval) or system.output_interval <= 0:
            problems.append(ConfigError(f"output_interval must be positive, got {system.output_interval!r}",
                                        source=src, key="experiment.output_interval"))
        elif not _multiple_of(system.output_interval, system.step_size)[1]:
            problems.append(ConfigError(
                f"output_interval {system.output_interval!r} s is not a multiple of the step size "
                f"h = {system.step_size!r} s", source=src, key="experiment.output_interval"))
    if system.algorithm not in ALGORITHMS:
        problems.append(ConfigError(f"unknown algorithm '{system.algorithm}'; use one of "
                                    + ", ".join(ALGORITHMS) + _did_you_mean(str(system.algorithm), ALGORITHMS),
                                    source=src, key="experiment.algorithm"))
    if (isinstance(system.init_max_iterations, bool) or not isinstance(system.init_max_iterations, int)
            or system.init_max_iterations < 2):
        problems.append(ConfigError(f"init_max_iterations must be an integer >= 2 (convergence shows as a "
                                    f"sweep that changes nothing after another one), got "
                                    f"{system.init_max_iterations!r}", source=src,
                                    key="experiment.init_max_iterations"))
    if system.tolerance is not None and (not number(system.tolerance) or system.tolerance <= 0):
        problems.append(ConfigError(f"tolerance must be positive, got {system.tolerance!r}",
                                    source=src, key="experiment.tolerance"))
    if system.order is not None:
        names = system.instance_names
        for i, name in enumerate(system.order):
            if name not in names:
                problems.append(ConfigError(f"unknown instance '{name}' in the order"
                                            + _did_you_mean(str(name), names),
                                            source=src, key=f"experiment.order[{i}]"))
        if not problems and sorted(system.order) != sorted(names):
            problems.append(ConfigError(
                "order must name every instance exactly once; got " + ", ".join(system.order)
                + " for instances " + ", ".join(names), source=src, key="experiment.order"))
    return problems


def validate_instances(system: SystemDescription) -> list[ConfigError]:
    """Problems with instance names, step multiples, start values and variable-step needs."""
    src = system.source
    problems = []
    seen = set()
    times_valid = not validate_experiment(system)
    for spec in system.instances:
        here = f"instances.{spec.name}"
        if not spec.name or "." in spec.name or spec.name in seen:
            problems.append(ConfigError(f"instance name '{spec.name}' must be non-empty, unique and "
                                        "without '.'", source=src, key=here))
        seen.add(spec.name)
        if (spec.fmu is None) == (spec.slave_class is None):
            problems.append(ConfigError("give exactly one of 'fmu' (a file) and 'python' (module:Class)",
                                        source=src, key=here))
        multiple = spec.step_multiple
        if isinstance(multiple, bool) or not isinstance(multiple, int) or multiple < 1:
            problems.append(ConfigError(f"step_multiple must be a positive integer, got {multiple!r}",
                                        source=src, key=f"{here}.step_multiple"))
            continue
        for name, value in spec.parameters:
            key = f"{here}.parameters.{name}"
            var = spec.model.variable(name)
            if var is None:
                problems.append(ConfigError(f"instance '{spec.name}' has no variable '{name}'"
                                            + _did_you_mean(name, spec.model.names), source=src, key=key))
            elif not var.settable:
                problems.append(ConfigError(
                    f"'{spec.name}.{name}' has causality '{var.causality}' and variability "
                    f"'{var.variability}'; only parameters and inputs (not constants) take start "
                    "values", source=src, key=key))
            else:
                try:
                    _coerce_start(value, var)
                except ValueError as exc:
                    problems.append(ConfigError(f"'{spec.name}.{name}' is {var.type}: {exc}",
                                                source=src, key=key))
        if problems or not times_valid:
            continue
        macro = multiple * system.step_size
        fits = _multiple_of(system.stop_time - system.start_time, macro)[1]
        if not fits and not spec.model.can_handle_variable_step:
            problems.append(ConfigError(
                f"the run of {system.stop_time - system.start_time!r} s is not a multiple of the "
                f"instance's step {macro!r} s (step_multiple {multiple} x h {system.step_size!r} s), "
                f"so its last step would be shortened, but the FMU '{spec.model.model_name}' has "
                "canHandleVariableCommunicationStepSize=false", source=src, key="experiment.stop_time"))
    return problems


def validate_connections(system: SystemDescription) -> list[ConfigError]:
    """Problems with connections: names, causality, types, inputs connected twice."""
    src = system.source
    problems = []
    targets: dict[str, int] = {}
    for i, connection in enumerate(system.connections):
        try:
            source_var = _resolve_name(system, connection.source, source=src, key=f"connections[{i}].from")
            target_var = _resolve_name(system, connection.target, source=src, key=f"connections[{i}].to")
        except ConfigError as exc:
            problems.append(exc)
            continue
        if source_var.causality != "output":
            problems.append(ConfigError(
                f"'{connection.source}' has causality '{source_var.causality}'; a connection must "
                "start at an output", source=src, key=f"connections[{i}].from"))
        if target_var.causality != "input":
            problems.append(ConfigError(
                f"'{connection.target}' has causality '{target_var.causality}'; a connection must "
                "end at an input", source=src, key=f"connections[{i}].to"))
        if source_var.type != target_var.type:
            problems.append(ConfigError(
                f"type mismatch: '{connection.source}' is {source_var.type} but '{connection.target}' "
                f"is {target_var.type}", source=src, key=f"connections[{i}]"))
        elif source_var.type not in NUMERIC_TYPES:
            problems.append(ConfigError(f"'{connection.source}' is a {source_var.type}; the master "
                                        "exchanges only Real, Integer, Boolean and Enumeration values",
                                        source=src, key=f"connections[{i}]"))
        if connection.target in targets:
            problems.append(ConfigError(
                f"input '{connection.target}' is connected twice (connections[{targets[connection.target]}] "
                f"and connections[{i}]); an input takes one source", source=src, key=f"connections[{i}].to"))
        targets.setdefault(connection.target, i)
    return problems


def validate_record(system: SystemDescription) -> list[ConfigError]:
    """Problems with the recorded variables."""
    if system.record is None:
        return []
    problems = []
    for i, name in enumerate(system.record):
        key = f"output.variables[{i}]"
        try:
            var = _resolve_name(system, name, source=system.source, key=key)
        except ConfigError as exc:
            problems.append(exc)
            continue
        if var.type not in NUMERIC_TYPES:
            problems.append(ConfigError(f"'{name}' is a {var.type}; only numeric variables can be "
                                        "recorded", source=system.source, key=key))
    if len(set(system.record)) != len(system.record):
        problems.append(ConfigError("a variable is listed twice", source=system.source, key="output.variables"))
    return problems


# ----------------------------------------------------------------------------------------
# TOML
# ----------------------------------------------------------------------------------------

def _check_keys(table: Mapping[str, Any], allowed: tuple[str, ...], *, source: str | None,
                where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"unknown key '{key}'" + _did_you_mean(key, allowed)
                              + "; allowed: " + ", ".join(allowed),
                              source=source, key=f"{where}.{key}" if where else key)


def _expect(value: Any, kind: type | tuple[type, ...], *, what: str, source: str | None, key: str):
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in
                                       (kind if isinstance(kind, tuple) else (kind,))):
        raise ConfigError(f"{what}, got {value!r}", source=source, key=key)
    return value


def system_from_dict(data: Mapping[str, Any], *, base_dir: Path | str = ".",
                     source: str | None = None,
                     fmu_paths: Mapping[str, str | os.PathLike] | None = None) -> SystemDescription:
    """Build a SystemDescription from parsed TOML data (the format is in the README, "The TOML format").

    Parameters
    ----------
    data : mapping
        The parsed file: tables ``experiment``, ``instances``, ``connections``, ``output``.
    base_dir : path
        FMU paths are relative to this directory (the config file's directory).
    source : str, optional
        The file name, for messages.
    fmu_paths : mapping, optional
        ``{instance: path}`` replacing the file's ``fmu`` of those instances (for FMUs
        built elsewhere, e.g. in a test's temporary directory).
    """
    fmu_paths = dict(fmu_paths or {})
    _check_keys(data, _TOP_KEYS, source=source, where="")
    experiment = _expect(data.get("experiment", {}), dict, what="[experiment] must be a table",
                         source=source, key="experiment")
    _check_keys(experiment, _EXPERIMENT_KEYS, source=source, where="experiment")
    for required in ("stop_time", "step_size"):
        if required not in experiment:
            raise ConfigError(f"missing required key '{required}'", source=source,
                              key=f"experiment.{required}")
    instances_table = _expect(data.get("instances"), dict,
                              what="[instances.NAME] tables are required", source=source, key="instances")
    if not instances_table:
        raise ConfigError("at least one instance is required", source=source, key="instances")
    base = Path(base_dir)
    instances = []
    for name, entry in instances_table.items():
        here = f"instances.{name}"
        _expect(entry, dict, what="an instance must be a table", source=source, key=here)
        _check_keys(entry, _INSTANCE_KEYS, source=source, where=here)
        slave_class = None
        fmu_path = None
        python = None
        if "fmu" in entry and "python" in entry:
            raise ConfigError("give 'fmu' or 'python', not both", source=source, key=here)
        if name in fmu_paths:
            fmu_path = Path(fmu_paths.pop(name)).resolve()
            model = read_model_info(fmu_path, source=source, key=f"{here}.fmu")
        elif "fmu" in entry:
            raw = _expect(entry["fmu"], str, what="'fmu' must be a path string", source=source, key=f"{here}.fmu")
            fmu_path = (base / raw).resolve()
            model = read_model_info(fmu_path, source=source, key=f"{here}.fmu")
        elif "python" in entry:
            python = _expect(entry["python"], str, what="'python' must be 'module:Class'",
                             source=source, key=f"{here}.python")
            slave_class = _import_slave_class(python, source=source, key=f"{here}.python")
            model = model_info_from_slave_class(slave_class)
        else:
            raise ConfigError("missing required key 'fmu' (path to the FMU, relative to this file)",
                              source=source, key=f"{here}.fmu")
        parameters = _expect(entry.get("parameters", {}), dict, what="parameters must be a table",
                             source=source, key=f"{here}.parameters")
        instances.append(InstanceSpec(name=name, model=model, fmu=fmu_path, slave_class=slave_class,
                                      step_multiple=entry.get("step_multiple", 1),
                                      parameters=tuple(parameters.items()), python=python))
    if fmu_paths:
        unknown = next(iter(fmu_paths))
        raise ConfigError(f"fmu_paths names unknown instance '{unknown}'"
                          + _did_you_mean(unknown, instances_table), source=source, key="instances")
    connections = []
    raw_connections = _expect(data.get("connections", []), list,
                              what="connections must be an array of {from, to} tables",
                              source=source, key="connections")
    for i, entry in enumerate(raw_connections):
        here = f"connections[{i}]"
        _expect(entry, dict, what="a connection must be a table {from = ..., to = ...}", source=source, key=here)
        _check_keys(entry, _CONNECTION_KEYS, source=source, where=here)
        for required in _CONNECTION_KEYS:
            if required not in entry:
                raise ConfigError(f"missing required key '{required}'", source=source, key=f"{here}.{required}")
            _expect(entry[required], str, what="must be 'instance.variable'", source=source,
                    key=f"{here}.{required}")
        connections.append(Connection(source=entry["from"], target=entry["to"]))
    output = _expect(data.get("output", {}), dict, what="[output] must be a table", source=source, key="output")
    _check_keys(output, _OUTPUT_KEYS, source=source, where="output")
    record = output.get("variables")
    if record is not None:
        _expect(record, list, what="variables must be an array of 'instance.variable' strings",
                source=source, key="output.variables")
        record = tuple(record)
    order = experiment.get("order")
    if order is not None:
        _expect(order, list, what="order must be an array of instance names", source=source,
                key="experiment.order")
        order = tuple(order)
    return SystemDescription(
        instances=tuple(instances), connections=tuple(connections),
        step_size=experiment["step_size"], stop_time=experiment["stop_time"],
        start_time=experiment.get("start_time", 0.0),
        output_interval=experiment.get("output_interval"),
        algorithm=experiment.get("algorithm", "jacobi"), order=order, record=record,
        init_max_iterations=experiment.get("init_max_iterations", 20),
        tolerance=experiment.get("tolerance"), source=source)


def load_system(path: str | os.PathLike, *,
                fmu_paths: Mapping[str, str | os.PathLike] | None = None) -> SystemDescription:
    """Read, resolve and validate a TOML system description.

    FMU paths in the file are relative to the file's directory.  `fmu_paths`
    (``{instance: path}``) replaces them for the instances it names.

    Raises
    ------
    ConfigError
        For a missing or malformed file or any broken rule; the message names the file,
        the key and the rule.
    """
    path = Path(path)
    source = str(path)
    try:
        with open(path, "rb") as stream:
            data = tomllib.load(stream)
    except FileNotFoundError:
        raise ConfigError("configuration file does not exist", source=source) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=source) from None
    return system_from_dict(data, base_dir=path.parent, source=source, fmu_paths=fmu_paths)
