"""The time grid's arithmetic: whole multiples of a step, step counts, finite numbers.

Shared by the system description's rules and the execution; nothing here knows FMUs.
"""
from __future__ import annotations

import math

__all__ = ["MULTIPLE_RTOL", "MAX_BASE_STEPS", "finite_number", "multiple_of"]

#: relative tolerance for "is a multiple of h" (floating-point input such as 0.1 / 0.0005)
MULTIPLE_RTOL = 1e-9

#: the most base steps a run may have (2**40: about 35 years of 1 ms steps); beyond it the
#: step counter and t0 + k h lose the exactness the master relies on
MAX_BASE_STEPS = 2 ** 40


def finite_number(value) -> bool:
    """A bool-free int or float that is finite as a double (a huge TOML integer is not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def multiple_of(span: float, step: float) -> tuple[int, bool]:
    """(number of steps of size `step` that cover `span`, whether they fit exactly)."""
    ratio = span / step
    if not math.isfinite(ratio):  # validate_experiment refuses such a run; no OverflowError here
        return 1, False
    nearest = round(ratio)
    if nearest >= 1 and abs(ratio - nearest) <= MULTIPLE_RTOL * max(1.0, abs(ratio)):
        return int(nearest), True
    return max(1, math.ceil(ratio)), False
