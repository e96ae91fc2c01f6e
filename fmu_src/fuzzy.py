"""Fuzzy logic system of Lin & Chen, section 3: Gaussian sets, fuzzy basis, rule tables.

The system uses a singleton fuzzifier, product inference and the centre-average
defuzzifier, (8).  On a full rule grid (every combination of one set per input
is a rule) the normalised fuzzy basis (10) factorises: xi(x) is the Kronecker
product of the per-input normalised membership vectors, because the
denominator of (10) is the product of the per-input sums.  :class:`FuzzyBasis`
evaluates it that way, in O(N) with a handful of numpy calls and no loop over
rules.

Rule ordering is row-major: the first input is the most significant index,
so rule ``l`` with set indices ``(k_1, ..., k_n)`` has
``l = (((k_1 n_2 + k_2) n_3 + k_3) ...)``, exactly ``np.ravel_multi_index``.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["GaussianGrid", "FuzzyBasis", "FuzzyRule", "RuleTable", "linguistic_labels"]

_NAMED_LABELS = {
    2: ("N", "P"),
    3: ("N", "ZE", "P"),
    5: ("NB", "NS", "ZE", "PS", "PB"),
    7: ("NB", "NM", "NS", "ZE", "PS", "PM", "PB"),
}

# Below this total matching degree the fast product may have lost precision
# to underflow; the basis is then recomputed with per-input rescaling.
_UNDERFLOW_GUARD = 1e-250


def linguistic_labels(count: int) -> tuple[str, ...]:
    """Linguistic labels of ``count`` fuzzy sets, in the order of their index.

    Parameters
    ----------
    count : int
        Number of sets on one input.

    Returns
    -------
    tuple of str
        2 sets: ``N P``; 3 sets: ``N ZE P``; 5 sets: ``NB NS ZE PS PB`` (the paper's); 7 sets:
        ``NB NM NS ZE PS PM PB``; any other count: the generic ``A1 ... A<count>``.
    """
    return _NAMED_LABELS.get(count, tuple(f"A{k + 1}" for k in range(count)))


@dataclass(frozen=True)
class GaussianGrid:
    """Gaussian fuzzy sets on each input; the rule base is their full grid.

    Membership of set k on input i: ``exp(-0.5 ((x_i - c_ik) / sigma_ik)^2)``.

    Parameters
    ----------
    centres : tuple of tuple of float
        One tuple of set centres per input (units of that input).  Counts may
        differ between inputs.
    widths : tuple of tuple of float
        Standard deviations sigma, same shape as ``centres``; each > 0.
    """

    centres: tuple[tuple[float, ...], ...]
    widths: tuple[tuple[float, ...], ...]

    def __post_init__(self):
        centres = tuple(tuple(float(c) for c in row) for row in self.centres)
        widths = tuple(tuple(float(s) for s in row) for row in self.widths)
        if not centres:
            raise ValueError("centres: need at least one input")
        if len(widths) != len(centres):
            raise ValueError(f"widths: need one tuple per input ({len(centres)}), got {len(widths)}")
        for i, (c_row, s_row) in enumerate(zip(centres, widths)):
            if not c_row:
                raise ValueError(f"centres[{i}]: need at least one fuzzy set")
            if len(s_row) != len(c_row):
                raise ValueError(f"widths[{i}]: need one width per centre ({len(c_row)}), got {len(s_row)}")
            if not all(math.isfinite(c) for c in c_row):
                raise ValueError(f"centres[{i}]: must be finite, got {c_row}")
            if not all(math.isfinite(s) and s > 0.0 for s in s_row):
                raise ValueError(f"widths[{i}]: must be finite and > 0, got {s_row}")
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "widths", widths)

    @classmethod
    def evenly_spaced(cls, *, n_inputs: int, count: int, span: float, width: float) -> "GaussianGrid":
        """The same ``count`` sets on every input, centres evenly spaced in [-span, span].

        Parameters
        ----------
        n_inputs : int
            Number of inputs (>= 1).
        count : int
            Sets per input (>= 2, so that the span is covered).
        span : float
            Outermost centre (> 0, units of the inputs).
        width : float
            Common standard deviation sigma (> 0).
        """
        if isinstance(n_inputs, bool) or not isinstance(n_inputs, (int, np.integer)) or n_inputs < 1:
            raise ValueError(f"n_inputs: must be an integer >= 1, got {n_inputs!r}")
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 2:
            raise ValueError(f"count: must be an integer >= 2, got {count!r}")
        if not (math.isfinite(span) and span > 0.0):
            raise ValueError(f"span: must be finite and > 0, got {span!r}")
        if not (math.isfinite(width) and width > 0.0):
            raise ValueError(f"width: must be finite and > 0, got {width!r}")
        row = tuple(float(c) for c in np.linspace(-span, span, int(count)))
        return cls(centres=(row,) * int(n_inputs), widths=((float(width),) * int(count),) * int(n_inputs))

    @classmethod
    def paper(cls, n_inputs: int = 4) -> "GaussianGrid":
        """The paper's sets (section 6): NB NS ZE PS PB at -0.4 ... 0.4, sigma = 1, on every input."""
        return cls.evenly_spaced(n_inputs=n_inputs, count=5, span=0.4, width=1.0)

    @property
    def n_inputs(self) -> int:
        """Number of inputs n."""
        return len(self.centres)

    @property
    def counts(self) -> tuple[int, ...]:
        """Number of sets on each input."""
        return tuple(len(row) for row in self.centres)

    @property
    def n_rules(self) -> int:
        """Number of rules N of the full grid (product of the counts)."""
        return math.prod(self.counts)

    def labels(self, i: int) -> tuple[str, ...]:
        """Linguistic labels of the sets on input ``i`` (0-based); see :func:`linguistic_labels`."""
        if not 0 <= i < self.n_inputs:
            raise ValueError(f"i: input index must be in [0, {self.n_inputs}), got {i!r}")
        return linguistic_labels(len(self.centres[i]))


class FuzzyBasis:
    """Normalised fuzzy basis functions xi(x) of (10) on the full rule grid of a :class:`GaussianGrid`.

    Parameters
    ----------
    grid : GaussianGrid
        Input fuzzy sets.

    Notes
    -----
    :meth:`matching_degrees` computes all memberships with one exp over a padded
    (n, max count) array, the denominator of (10) as the product of the per-input
    sums (one matrix-vector product), and the Kronecker product of the memberships
    with broadcast outer products into preallocated buffers (two calls for the
    paper's four inputs).  :meth:`evaluate` divides by the denominator.  If the
    denominator underflows (narrow sets, far-away x), the basis is recomputed with
    each input's memberships rescaled by their largest exponent, which (10) is
    invariant to.
    """

    def __init__(self, grid: GaussianGrid):
        self.grid = grid
        self.counts = grid.counts
        self.n_inputs = grid.n_inputs
        self.n_rules = grid.n_rules
        self._input_of_set = np.repeat(np.arange(self.n_inputs), self.counts)
        self._centres = np.concatenate([np.asarray(row) for row in grid.centres])
        self._inv_widths = 1.0 / np.concatenate([np.asarray(row) for row in grid.widths])
        self._starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.intp)
        # Padded (n, max count) layout so that one broadcast call covers every
        # input; a padding entry has its centre at infinity, so its membership is 0.
        widest = max(self.counts)
        self._padded_centres = np.full((self.n_inputs, widest), np.inf)
        self._exponent_scale = np.full((self.n_inputs, widest), -0.5)  # -0.5 / sigma^2
        for i, (c_row, s_row) in enumerate(zip(grid.centres, grid.widths)):
            self._padded_centres[i, :len(c_row)] = c_row
            self._exponent_scale[i, :len(c_row)] = -0.5 / np.square(s_row)
        self._x_column = np.zeros((self.n_inputs, 1))
        self._deviation = np.empty((self.n_inputs, widest))
        self._mu = np.empty((self.n_inputs, widest))
        self._ones = np.ones(widest)
        self._set_sums = np.empty(self.n_inputs)
        self._stages = self._kronecker_plan()

    def _kronecker_plan(self) -> list:
        """Operands of the Kronecker stages: (left view, right view, own target or None, shape).

        A target of None is the caller's output buffer, reshaped to ``shape``.  With the
        same count on every input and an even number of inputs, the first stage forms
        all the pairwise products (input 2k with input 2k + 1) in one broadcast call, so
        the paper's 4 inputs need 2 calls instead of 3.
        """
        counts = self.counts
        mu = self._mu
        if self.n_inputs == 1:
            return []
        stages = []
        if self.n_inputs % 2 == 0 and len(set(counts)) == 1:
            count, pairs = counts[0], self.n_inputs // 2
            shape = (pairs, count, count)
            target = None if pairs == 1 else np.empty(shape)
            stages.append((mu[0::2, :, None], mu[1::2, None, :], target, shape))
            if pairs == 1:
                return stages
            factors = [target[k].reshape(-1) for k in range(pairs)]
        else:
            factors = [mu[i, :c] for i, c in enumerate(counts)]
        current = factors[0]
        for k, factor in enumerate(factors[1:]):
            last = k == len(factors) - 2
            shape = (current.size, factor.size)
            target = None if last else np.empty(shape)
            stages.append((current[:, None], factor[None, :], target, shape))
            if not last:
                current = target.reshape(-1)
        return stages

    def memberships(self, x) -> list[np.ndarray]:
        """Unnormalised memberships of each input's sets.

        Parameters
        ----------
        x : array_like, shape (n,)

        Returns
        -------
        list of ndarray
            Entry i has shape (counts[i],): ``exp(-0.5 ((x_i - c_ik)/sigma_ik)^2)``.
        """
        x = self._check_x(x)
        z = (x[self._input_of_set] - self._centres) * self._inv_widths
        mu = np.exp(-0.5 * z * z)
        return [mu[s:s + c].copy() for s, c in zip(self._starts, self.counts)]

    def evaluate(self, x, out: np.ndarray | None = None) -> np.ndarray:
        """The normalised basis xi(x) of (10), via the Kronecker product.

        Parameters
        ----------
        x : array_like, shape (n,)
            Input (the controller's state x).
        out : ndarray, shape (N,), optional
            Buffer to write into (float64, C-contiguous); a new array if None.

        Returns
        -------
        ndarray, shape (N,)
            xi, non-negative, summing to 1; rule order row-major (first input most significant).
        """
        if out is None:
            out = np.empty(self.n_rules)
        total = self.matching_degrees(x, out)
        np.multiply(out, 1.0 / total, out=out)
        return out

    def matching_degrees(self, x, out: np.ndarray) -> float:
        """The numerator of (10) for every rule, and its denominator: ``xi(x) = out / total``.

        The per-step form of :meth:`evaluate`: the division by the denominator is left
        to the caller, who can fold it into a scalar it multiplies by anyway.

        Parameters
        ----------
        x : sequence of float or ndarray, shape (n,)
            Input (the controller's state x).
        out : ndarray, shape (N,)
            Buffer (float64, C-contiguous) that receives the matching degrees, each in
            [0, 1]: the product of the rule's memberships, each <= 1.

        Returns
        -------
        total : float
            The denominator of (10), the sum of ``out`` (the product of the per-input
            membership sums), > 0.  When that sum underflows, ``out`` holds xi itself
            (recomputed with per-input rescaling) and ``total`` is 1.0.
        """
        if len(x) != self.n_inputs:
            raise ValueError(f"x: expected {self.n_inputs} inputs, got {len(x)}")
        mu = self._mu
        self._x_column[:, 0] = x
        deviation = self._deviation
        # exp(-0.5 ((x_i - c_ik) / sigma_ik)^2) for all sets of all inputs: one exp
        np.subtract(self._x_column, self._padded_centres, out=deviation)
        np.multiply(deviation, self._exponent_scale, out=mu)
        np.multiply(mu, deviation, out=mu)
        np.exp(mu, out=mu)
        # The denominator of (10) is the product of the per-input sums.
        total = math.prod(np.dot(mu, self._ones, out=self._set_sums).tolist())
        if not total > _UNDERFLOW_GUARD:
            self._evaluate_rescaled(x, out)
            return 1.0
        if self.n_inputs == 1:
            out[:] = mu[0]
            return total
        for left, right, target, shape in self._stages:
            np.multiply(left, right, out=out.reshape(shape) if target is None else target)
        return total

    def _kronecker(self, factors, out):
        if len(factors) == 1:
            out[:] = factors[0]
            return
        current = factors[0]
        for k, factor in enumerate(factors[1:]):
            target = out if k == len(factors) - 2 else np.empty(current.size * factor.size)
            np.multiply(current[:, None], factor[None, :], out=target.reshape(current.size, factor.size))
            current = target

    def _evaluate_rescaled(self, x, out):
        x = self._check_x(x)
        z = (x[self._input_of_set] - self._centres) * self._inv_widths
        exponent = -0.5 * z * z
        factors = []
        for s, c in zip(self._starts, self.counts):
            part = np.exp(exponent[s:s + c] - exponent[s:s + c].max())
            factors.append(part / part.sum())
        self._kronecker(factors, out)
        np.multiply(out, 1.0 / out.sum(), out=out)
        return out

    def product_form(self, x) -> np.ndarray:
        """xi(x) by (10) literally: explicit products over the full rule grid (for tests).

        Parameters
        ----------
        x : array_like, shape (n,)

        Returns
        -------
        ndarray, shape (N,)
        """
        mu = self.memberships(x)
        rule_sets = np.indices(self.counts).reshape(self.n_inputs, -1)  # (n, N) set index per rule
        matching = np.ones(self.n_rules)
        for i in range(self.n_inputs):
            matching *= mu[i][rule_sets[i]]
        return matching / matching.sum()

    def _check_x(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_inputs,):
            raise ValueError(f"x: expected shape ({self.n_inputs},), got {x.shape}")
        return x


@dataclass(frozen=True)
class FuzzyRule:
    """One rule of (7) with a singleton consequent: IF x_i is A_ik and ... THEN c.

    Parameters
    ----------
    antecedent : tuple of (int, int)
        ``(input index, set index)`` pairs, 0-based; inputs not named match any set.
    consequent : float
        Centre c of the consequent set (units of the output).
    """

    antecedent: tuple[tuple[int, int], ...]
    consequent: float


_RULE_PATTERN = re.compile(r"^\s*if\s+(?P<antecedent>.+?)\s+then\s+(?:(?P<output>\w+)\s+is\s+)?"
                           r"(?P<value>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$", re.IGNORECASE)
_CLAUSE_PATTERN = re.compile(r"^\s*(?P<name>\w+)\s+is\s+(?P<label>\w+)\s*$", re.IGNORECASE)


class RuleTable:
    """Linguistic rules (7) turned into the consequent vector of (8)-(9) on the full grid.

    A rule such as ``"IF x1 is NB and x3 is ZE THEN 2.5"`` sets the consequent
    of every grid rule whose set on input 1 is NB and on input 3 is ZE (inputs
    it does not name match any set) to 2.5.  Rules are applied in order, so a
    later, more specific rule overrides an earlier, broader one.  Grid rules no
    rule mentions keep ``default``.  The result initialises a row of phi or
    theta, or a w_ij, of the controller: then ``consequents() @ xi(x)`` is the
    fuzzy system's output (8).

    Parameters
    ----------
    grid : GaussianGrid
        Input sets; labels per :meth:`GaussianGrid.labels`.
    rules : sequence of str or FuzzyRule
        The rules, in order of application.
    input_names : sequence of str, optional
        Names of the inputs (e.g. ``("q1", "dq1", "q2", "dq2")``); ``x1 ... xn``
        (1-based) are always accepted as well.  Matching is case-insensitive.
    default : float
        Consequent of grid rules not covered (the paper starts from 0).
    """

    def __init__(self, grid: GaussianGrid, rules: Sequence[str | FuzzyRule] = (), *,
                 input_names: Sequence[str] | None = None, default: float = 0.0):
        if not math.isfinite(default):
            raise ValueError(f"default: must be finite, got {default!r}")
        self.grid = grid
        self.default = float(default)
        self._names = {f"x{i + 1}": i for i in range(grid.n_inputs)}
        if input_names is not None:
            if len(input_names) != grid.n_inputs:
                raise ValueError(f"input_names: need {grid.n_inputs} names, got {len(input_names)}")
            self._names.update({name.lower(): i for i, name in enumerate(input_names)})
        self.rules = tuple(rule if isinstance(rule, FuzzyRule) else self.parse(rule) for rule in rules)
        for rule in self.rules:
            self._check_rule(rule)

    def parse(self, text: str) -> FuzzyRule:
        """Parse ``"IF <input> is <label> [and <input> is <label> ...] THEN [<output> is] <number>"``.

        Raises
        ------
        ValueError
            Malformed text, an unknown input or label, or an input named twice.
        """
        match = _RULE_PATTERN.match(text)
        if match is None:
            raise ValueError(f"rule: expected 'IF <input> is <label> [and ...] THEN <number>', got {text!r}")
        antecedent = []
        for clause in re.split(r"\s+and\s+", match["antecedent"], flags=re.IGNORECASE):
            parts = _CLAUSE_PATTERN.match(clause)
            if parts is None:
                raise ValueError(f"rule: clause {clause!r} is not '<input> is <label>' in {text!r}")
            name = parts["name"].lower()
            if name not in self._names:
                raise ValueError(f"rule: unknown input {parts['name']!r} in {text!r}; "
                                 f"known inputs: {sorted(self._names)}")
            i = self._names[name]
            labels = [label.upper() for label in self.grid.labels(i)]
            label = parts["label"].upper()
            if label not in labels:
                raise ValueError(f"rule: unknown label {parts['label']!r} for input {parts['name']!r} "
                                 f"in {text!r}; known labels: {self.grid.labels(i)}")
            antecedent.append((i, labels.index(label)))
        return FuzzyRule(antecedent=tuple(antecedent), consequent=float(match["value"]))

    def _check_rule(self, rule: FuzzyRule):
        inputs = [i for i, _ in rule.antecedent]
        if len(set(inputs)) != len(inputs):
            raise ValueError(f"rule: an input appears twice in the antecedent {rule.antecedent}")
        for i, k in rule.antecedent:
            if not 0 <= i < self.grid.n_inputs:
                raise ValueError(f"rule: input index {i} outside [0, {self.grid.n_inputs})")
            if not 0 <= k < self.grid.counts[i]:
                raise ValueError(f"rule: set index {k} outside [0, {self.grid.counts[i]}) on input {i}")
        if not math.isfinite(rule.consequent):
            raise ValueError(f"rule: consequent must be finite, got {rule.consequent!r}")

    def consequents(self) -> np.ndarray:
        """Consequent centres c^l of all N grid rules, in the basis' row-major order.

        Returns
        -------
        ndarray, shape (N,)
        """
        table = np.full(self.grid.counts, self.default)
        for rule in self.rules:
            index = [slice(None)] * self.grid.n_inputs
            for i, k in rule.antecedent:
                index[i] = k
            table[tuple(index)] = rule.consequent
        return table.reshape(-1)

    def output(self, x) -> float:
        """The fuzzy system's output (8) at ``x``: ``sum_l mu^l c^l / sum_l mu^l``."""
        return float(self.consequents() @ FuzzyBasis(self.grid).evaluate(np.asarray(x, dtype=float)))
