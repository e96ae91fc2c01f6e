"""SI base-unit exponents of FMI/Modelica unit strings such as ``rad/s2`` or ``rad/(N.s2)``.

SSP 1.0 (``ssc:Unit``) and FMI 2.0 (``BaseUnit``) describe a unit by the exponents of the
SI base units kg, m, s, A, K, mol, cd and rad, with a factor and an offset. An FMU's
modelDescription may give those in its ``UnitDefinitions``; when it only names the unit,
:func:`parse_unit` reads the name in the unit syntax of the Modelica specification
(section 19.1): factors joined by ``.``, an integer exponent after each symbol, one ``/``,
parentheses around a compound denominator, and an optional decimal prefix.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = ["BASE_UNITS", "SIUnit", "parse_unit"]

#: the SI base units of SSP 1.0's and FMI 2.0's BaseUnit, in their order
BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


@dataclass(frozen=True)
class SIUnit:
    """A unit as SI exponents: value_in_SI = factor * value + offset.

    Parameters
    ----------
    exponents : tuple of int
        One exponent per entry of :data:`BASE_UNITS`.
    factor, offset : float
    """

    exponents: tuple[int, ...] = (0,) * len(BASE_UNITS)
    factor: float = 1.0
    offset: float = 0.0

    def __mul__(self, other: "SIUnit") -> "SIUnit":
        return SIUnit(tuple(a + b for a, b in zip(self.exponents, other.exponents)), self.factor * other.factor)

    def __pow__(self, power: int) -> "SIUnit":
        return SIUnit(tuple(a * power for a in self.exponents), self.factor ** power)

    def attributes(self) -> dict[str, str]:
        """The non-default BaseUnit attributes as XML strings (``{"rad": "1", "s": "-1"}``)."""
        out = {name: str(value) for name, value in zip(BASE_UNITS, self.exponents) if value}
        if self.factor != 1.0:
            out["factor"] = repr(float(self.factor))
        if self.offset != 0.0:
            out["offset"] = repr(float(self.offset))
        return out


def _unit(factor: float = 1.0, **exponents: int) -> SIUnit:
    return SIUnit(tuple(exponents.get(name, 0) for name in BASE_UNITS), factor)


_SYMBOLS = {
    "1": _unit(), "kg": _unit(kg=1), "g": _unit(1e-3, kg=1), "m": _unit(m=1), "s": _unit(s=1),
    "A": _unit(A=1), "K": _unit(K=1), "mol": _unit(mol=1), "cd": _unit(cd=1), "rad": _unit(rad=1),
    "N": _unit(kg=1, m=1, s=-2), "J": _unit(kg=1, m=2, s=-2), "W": _unit(kg=1, m=2, s=-3),
    "Pa": _unit(kg=1, m=-1, s=-2), "Hz": _unit(s=-1), "C": _unit(s=1, A=1),
    "V": _unit(kg=1, m=2, s=-3, A=-1), "Ohm": _unit(kg=1, m=2, s=-3, A=-2),
    "deg": _unit(math.pi / 180, rad=1), "min": _unit(60.0, s=1), "h": _unit(3600.0, s=1),
    "l": _unit(1e-3, m=3), "bar": _unit(1e5, kg=1, m=-1, s=-2),
}
_PREFIXES = {"G": 1e9, "M": 1e6, "k": 1e3, "h": 1e2, "d": 1e-1, "c": 1e-2, "m": 1e-3, "u": 1e-6,
             "n": 1e-9, "p": 1e-12}
_FACTOR = re.compile(r"^([A-Za-z]+)([+-]?\d+)?$")


def _operand(symbol: str) -> SIUnit | None:
    if symbol in _SYMBOLS:
        return _SYMBOLS[symbol]
    prefix, rest = symbol[:1], symbol[1:]
    if prefix in _PREFIXES and rest in _SYMBOLS and rest not in ("1", "kg"):
        base = _SYMBOLS[rest]
        return SIUnit(base.exponents, base.factor * _PREFIXES[prefix])
    return None


def _product(text: str) -> SIUnit | None:
    if text == "1":
        return _SYMBOLS["1"]
    if text.startswith("(") and text.endswith(")"):
        return _expression(text[1:-1])
    total = _SYMBOLS["1"]
    for factor in text.split("."):
        match = _FACTOR.match(factor)
        if match is None:
            return None
        operand = _operand(match.group(1))
        if operand is None:
            return None
        total = total * operand ** int(match.group(2) or 1)
    return total


def _expression(text: str) -> SIUnit | None:
    numerator, slash, denominator = text.partition("/")
    top = _product(numerator)
    if top is None or not slash:
        return top
    bottom = _product(denominator)
    return None if bottom is None else top * bottom ** -1


def parse_unit(name: str) -> SIUnit | None:
    """The SI form of the unit called `name`, or None when the name is not in the syntax.

    Examples
    --------
    >>> parse_unit("rad/(N.s2)").attributes()
    {'kg': '-1', 'm': '-1', 'rad': '1'}
    >>> parse_unit("furlong") is None
    True
    """
    text = name.strip()
    if not text or " " in text:
        return None
    return _expression(text)
