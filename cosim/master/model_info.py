"""What one FMU (or in-process slave class) offers: its variables, and how their values are typed.

:func:`read_model_info` reads and checks an FMU's ``modelDescription.xml``;
:func:`model_info_from_slave_class` does the same for a pythonfmu slave class run
in-process.  :func:`parse_value` types a command-line value by the variable's FMI type.
Nothing here instantiates an FMU.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from xml.etree import ElementTree
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

__all__ = ["VariableInfo", "ModelInfo", "read_model_info", "model_info_from_slave_class",
           "parse_value", "coerce_start"]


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


def coerce_start(value: Any, var: VariableInfo) -> bool | int | float | str:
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

