"""Reading a TOML system description into a checked :class:`~cosim.master.description.SystemDescription`.

The file format is documented in docs/toml-format.md.  Every problem is a
:class:`~cosim.master.errors.ConfigError` naming the file, the key and the rule.
"""
from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from typing import Any, Mapping

from .description import Connection, InstanceSpec, SystemDescription
from .errors import ConfigError, did_you_mean as _did_you_mean
from .model_info import model_info_from_slave_class, read_model_info

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = ["load_system", "system_from_dict"]

_TOP_KEYS = ("experiment", "instances", "connections", "output")
_EXPERIMENT_KEYS = ("start_time", "stop_time", "step_size", "output_interval", "algorithm",
                    "order", "init_max_iterations", "tolerance")
_INSTANCE_KEYS = ("fmu", "python", "step_multiple", "parameters")
_CONNECTION_KEYS = ("from", "to")
_OUTPUT_KEYS = ("variables",)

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
    """Build a SystemDescription from parsed TOML data (the format is in docs/toml-format.md).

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
