"""The system description: which instances, how they are connected, and how time advances.

A :class:`SystemDescription` is plain data, checked when it is built: ``validate_*``
functions return the rules it breaks as a list of problems, and
:meth:`SystemDescription.check` raises the first one as a :class:`~cosim.master.errors.ConfigError`
naming the source file, the key and the rule.  An execution built from it never meets a
bad name or a bad setting.  Reading a TOML file into one is :mod:`cosim.master.loading`.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .archive import DEFAULT_MAX_EXTRACTED_BYTES, validate_limits
from .errors import ConfigError, did_you_mean as _did_you_mean
from .timing import MAX_BASE_STEPS, finite_number, multiple_of
from .model_info import ModelInfo, VariableInfo, coerce_start as _coerce_start, parse_value, read_model_info

__all__ = [
    "ALGORITHMS", "NUMERIC_TYPES", "InstanceSpec", "Connection", "SystemDescription",
    "validate_experiment", "validate_instances", "validate_connections", "validate_record",
    "validate_limits", "MAX_BASE_STEPS",
]

#: the coupling algorithms the master implements
ALGORITHMS = ("jacobi", "gauss-seidel")

#: FMI 2.0 types the master can exchange and record (String can only be set as a start value)
NUMERIC_TYPES = ("Real", "Integer", "Boolean", "Enumeration")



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
    max_extracted_bytes : int
        The most bytes one FMU may extract to (``[limits] max_extracted_bytes``).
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
    max_extracted_bytes: int = DEFAULT_MAX_EXTRACTED_BYTES

    def __post_init__(self):
        self.check()
        # start values typed by their variables: an Enumeration given by item name holds its
        # value, a Real given as a TOML integer a float (check() proved that they convert)
        typed = tuple(dataclasses.replace(spec, parameters=tuple(
            (name, _coerce_start(value, spec.model.variable(name))) for name, value in spec.parameters))
            for spec in self.instances)
        object.__setattr__(self, "instances", typed)

    # -- checks -------------------------------------------------------------------------
    def validate(self) -> list[ConfigError]:
        """Every rule this description breaks, as ConfigErrors (empty when valid)."""
        return (validate_experiment(self) + validate_limits(self) + validate_instances(self)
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
        count, _ = multiple_of(self.stop_time - self.start_time, self.step_size)
        return count

    @property
    def shortened_last_step(self) -> bool:
        return not multiple_of(self.stop_time - self.start_time, self.step_size)[1]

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
                raise ConfigError(var.start_value_refusal(qualified_name), source=self.source, key=here)
            try:
                typed = (parse_value(value, var) if isinstance(value, str) and var.type != "String"
                         else _coerce_start(value, var))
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
        model = read_model_info(fmu, source=self.source, key=f"instances.{instance}.fmu",
                                max_extracted_bytes=self.max_extracted_bytes)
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
            "limits": {"max_extracted_bytes": self.max_extracted_bytes},
            "instances": instances,
            "connections": [{"from": c.source, "to": c.target} for c in self.connections],
            "output": {"variables": list(self.recorded_variables())},
        }


_REPLACEABLE = ("step_size", "stop_time", "start_time", "output_interval", "algorithm", "order",
                "record", "init_max_iterations", "tolerance", "connections", "instances",
                "max_extracted_bytes")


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
        return finite_number(value)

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
    steps = (system.stop_time - system.start_time) / system.step_size
    if not steps <= MAX_BASE_STEPS:  # also catches inf from an overflowing span
        problems.append(ConfigError(
            f"the run from {system.start_time!r} s to {system.stop_time!r} s in steps of "
            f"{system.step_size!r} s has {steps:.3g} base steps, more than the {MAX_BASE_STEPS} "
            "the master counts exactly", source=src, key="experiment.stop_time"))
        return problems
    if system.output_interval is not None:
        if not number(system.output_interval) or system.output_interval <= 0:
            problems.append(ConfigError(f"output_interval must be positive, got {system.output_interval!r}",
                                        source=src, key="experiment.output_interval"))
        elif not multiple_of(system.output_interval, system.step_size)[1]:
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
        if (isinstance(multiple, bool) or not isinstance(multiple, int) or multiple < 1
                or multiple > MAX_BASE_STEPS):
            problems.append(ConfigError(f"step_multiple must be a positive integer of at most "
                                        f"{MAX_BASE_STEPS}, got {multiple!r}",
                                        source=src, key=f"{here}.step_multiple"))
            continue
        for name, value in spec.parameters:
            key = f"{here}.parameters.{name}"
            var = spec.model.variable(name)
            if var is None:
                problems.append(ConfigError(f"instance '{spec.name}' has no variable '{name}'"
                                            + _did_you_mean(name, spec.model.names), source=src, key=key))
            elif not var.settable:
                problems.append(ConfigError(var.start_value_refusal(f"{spec.name}.{name}"),
                                            source=src, key=key))
            else:
                try:
                    _coerce_start(value, var)
                except ValueError as exc:
                    problems.append(ConfigError(f"'{spec.name}.{name}' is {var.type}: {exc}",
                                                source=src, key=key))
        if problems or not times_valid:
            continue
        macro = multiple * system.step_size
        fits = multiple_of(system.stop_time - system.start_time, macro)[1]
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
