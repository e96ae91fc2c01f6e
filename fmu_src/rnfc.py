"""The robust neuro-fuzzy controller (RNFC) of Lin & Chen, sections 2, 4 and 5.

For the paper's class y^(r) = f(x) + G(x) u + d (1): m outputs y_i of relative degrees r_i,
x = [y_1, ..., y_1^(r_1 - 1), ..., y_m, ..., y_m^(r_m - 1)] (n = sum r_i entries).  Control law
(docs/model.md, "The controller" and "The controller for the class"), with e = yd - y stacked
like x::

    xi = basis(x)                         fuzzy basis (10), shared by f_hat, G_hat and u_D
    f_hat = theta xi,  G_hat = w xi       fuzzy descriptions of f and G
    s = B^T P e                           P from the Riccati-like equation (29)
    u_r = -R^-1 s                         (25)
    u_I = G_hat^-1 [-f_hat + yd^(r) + Lambda^T e - u_r]     (15), (20)
    u_D = phi xi - G_hat^-1 u_r           (16)
    u = lam u_D + (1 - lam) u_I           (17), clipped by a design's saturation

with Lambda_i^T e_i = alpha_ir e_i + ... + alpha_i1 e_i^(r_i - 1) and A, B of (5) block
diagonal (companion blocks of the reference models h_i (3)).  Adaptive laws, with
K = B G_hat standing in for the unknown B G (docs/model.md)::

    phi_i'  =  alpha (G_hat^T s)_i xi     (26)
    theta_i' = -beta s_i xi               (27)
    w_ij'   = -gamma s_i u_I,j xi         (28)

held on a step where the saturation clipped, and followed by projection onto bounded
sets ((21)-(23)): each row of phi and theta onto a Euclidean ball, and w onto a box.  The
default box, w_ii in [g_min, g_max] and |w_ij| <= w_offdiag_max with (m - 1) w_offdiag_max
< g_min, keeps G_hat(x) strictly diagonally dominant for every x, since xi is a convex
weight vector; a design's G_hat box G0 +- T with rho(|G0^-1| T) < 1 keeps it invertible
(docs/model.md, "The G_hat box").

``RNFCController(params, reference=...)`` is the pendulum's controller (every r_i = 2);
``RNFCController.from_design(design)`` takes any :class:`fmu_src.design.ControllerDesign`.
"""
from __future__ import annotations

import functools
import math
import os
import re
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from .compiled_linalg import dger, solve_continuous_lyapunov

from .design import MAX_RELATIVE_DEGREE, ControllerDesign, GHatBox, InitialRules, OutputDesign, PremiseSets
from .fuzzy import FuzzyBasis, GaussianGrid, RuleTable
from .reference import ReferenceTrajectory, Sinusoid

__all__ = [
    "RNFCParameters", "validate_rnfc_parameters", "reference_model_matrices", "RiccatiSolution",
    "solve_riccati_like", "ControlOutput", "ParameterLayout", "RNFCController",
    "decoupled_indirect_control", "sample_layout", "companion_matrices", "hurwitz_problem",
    "validate_design", "check_design", "classic_design", "design_grid", "MAX_RULES",
]

_STATE_FORMAT = "rnfc-controller-state/1"
# Relative tolerance below which an eigenvalue of 2 R^-1 - rho^-2 I counts as zero.
_CONDITION_33_TOLERANCE = 1e-10
_RICCATI_RESIDUAL_LIMIT = 1e-9
#: the largest rule grid a controller accepts (31^4 = 923,521 is allowed; 32^4 is not)
MAX_RULES = 1_000_000

_INT_FIELDS = ("mf_count",)
_BOOL_FIELDS = ("adaptation",)


@dataclass(frozen=True)
class RNFCParameters:
    """Design parameters of the RNFC; names follow the paper and the FMU variables.

    Parameters
    ----------
    rho : float
        Prescribed attenuation level rho of (29), > 0.
    lam : float
        Weight lambda of the direct part in (17), in [0, 1].
    alpha, beta, gamma : float
        Adaptation gains of (26), (27), (28), > 0 (1/s per unit of the law).
    q_weight : float
        Q = q_weight I (n x n) in (29), > 0.
    r_weight : float or None
        R = r_weight I (m x m) in (25), (29); None or 0 means R = 2 rho^2 I (the
        paper's choice).  Must satisfy condition (33): 0 < r_weight <= 2 rho^2.
    alpha1, alpha2 : float
        Reference model h(s) = s^2 + alpha1 s + alpha2 of (3), both > 0 (Hurwitz).
    mf_count : int
        Gaussian sets per input (>= 2); N = mf_count^(2m) rules.
    mf_span : float
        Outermost set centre (> 0); centres evenly spaced in [-mf_span, mf_span].
    mf_width : float
        Standard deviation of every set (> 0).
    g0 : float
        Initial w_ii (so G_hat starts at g0 I); in [g_min, g_max].
    g_min, g_max : float
        Box bounds on the diagonal consequents w_ii, 0 < g_min < g_max.
    w_offdiag_max : float
        Bound delta on |w_ij|, i != j; >= 0 and (m - 1) delta < g_min.
    phi_max, theta_max : float
        Euclidean bounds on each row of phi and theta ((21)-(22)), > 0.
    adaptation : bool
        False freezes phi, theta and w.
    """

    rho: float = 0.04
    lam: float = 0.5
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.01
    q_weight: float = 10.0
    r_weight: float | None = None
    alpha1: float = 2.0
    alpha2: float = 1.0
    mf_count: int = 5
    mf_span: float = 0.4
    mf_width: float = 1.0
    g0: float = 1.0
    g_min: float = 0.1
    g_max: float = 100.0
    w_offdiag_max: float = 0.05
    phi_max: float = 1000.0
    theta_max: float = 1000.0
    adaptation: bool = True

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "r_weight" and value is None:
                continue
            if f.name in _BOOL_FIELDS:
                if not isinstance(value, (bool, np.bool_, int, np.integer)) or value not in (0, 1):
                    raise ValueError(f"{f.name}: must be a bool, got {value!r}")
                object.__setattr__(self, f.name, bool(value))
            elif f.name in _INT_FIELDS:
                try:
                    integral = not isinstance(value, (bool, np.bool_)) and float(value).is_integer()
                except (TypeError, ValueError, OverflowError):
                    integral = False
                if not integral:
                    raise ValueError(f"{f.name}: must be an integer, got {value!r}")
                object.__setattr__(self, f.name, int(value))
            else:
                try:
                    number = float(value)
                except (TypeError, ValueError):
                    raise ValueError(f"{f.name}: must be a real number, got {value!r}") from None
                object.__setattr__(self, f.name, number)
        self.check()

    @property
    def r_value(self) -> float:
        """The effective R scalar: r_weight, or 2 rho^2 when r_weight is None or 0."""
        if self.r_weight is None or self.r_weight == 0.0:
            return 2.0 * self.rho ** 2
        return self.r_weight

    def check(self, *, m: int = 2) -> None:
        """Raise ValueError naming the first violated rule (see :func:`validate_rnfc_parameters`)."""
        problems = validate_rnfc_parameters(self, m=m)
        if problems:
            raise ValueError("; ".join(problems))


#: where x^2 and x^-2 are both finite, normal doubles (parameters that the controller squares)
_SQUARE_RANGE = (1e-150, 1e150)


def validate_rnfc_parameters(params: RNFCParameters, *, m: int = 2, ignore=()) -> list[str]:
    """Problems with ``params`` for a controller of ``m`` outputs, one message per broken rule.

    Parameters
    ----------
    params : RNFCParameters
    m : int
        Number of outputs (the rule on w_offdiag_max depends on it).
    ignore : collection of str
        Fields whose rules are not checked (a controller design does not use alpha1,
        alpha2 and mf_*, nor, with a G_hat box, g0, g_min, g_max and w_offdiag_max).

    Returns
    -------
    list of str
        Each message starts with the parameter's name; empty when all rules hold.
    """
    ignored = frozenset(ignore)
    if ignored:
        # a message names its fields before the first colon ("alpha1, alpha2: ...")
        return [problem for problem in validate_rnfc_parameters(params, m=m)
                if not set(problem.split(":", 1)[0].split(", ")) <= ignored]
    problems = []
    for f in fields(params):
        value = getattr(params, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{f.name}: must be finite, got {value!r}")
    if problems:
        return problems
    p = params
    if not p.rho > 0.0:
        problems.append(f"rho: must be > 0, got {p.rho!r}")
    for name in ("rho", "mf_width", "theta_max", "phi_max"):
        # the controller uses the square and the inverse square of these: both must be finite
        value = getattr(p, name)
        if value > 0.0 and not _SQUARE_RANGE[0] <= value <= _SQUARE_RANGE[1]:
            problems.append(f"{name}: must lie in [{_SQUARE_RANGE[0]:g}, {_SQUARE_RANGE[1]:g}] so that "
                            f"{name}^2 and {name}^-2 are finite doubles, got {value!r}")
    if problems:
        return problems
    if not 0.0 <= p.lam <= 1.0:
        problems.append(f"lam: lambda of (17) must lie in [0, 1], got {p.lam!r}")
    for name in ("alpha", "beta", "gamma", "q_weight", "mf_span", "mf_width", "phi_max", "theta_max"):
        if not getattr(p, name) > 0.0:
            problems.append(f"{name}: must be > 0, got {getattr(p, name)!r}")
    if p.r_weight is not None and p.r_weight < 0.0:
        problems.append(f"r_weight: must be > 0 (or 0/None for 2 rho^2), got {p.r_weight!r}")
    elif p.rho > 0.0 and p.r_value > 2.0 * p.rho ** 2 * (1.0 + 1e-12):
        problems.append(f"r_weight: condition (33) requires R <= 2 rho^2 = {2.0 * p.rho ** 2!r}, "
                        f"got {p.r_weight!r}")
    if not p.alpha1 > 0.0 or not p.alpha2 > 0.0:
        problems.append(f"alpha1, alpha2: the reference model s^2 + alpha1 s + alpha2 is Hurwitz only for "
                        f"alpha1 > 0 and alpha2 > 0, got alpha1={p.alpha1!r}, alpha2={p.alpha2!r}")
    if p.mf_count < 2:
        problems.append(f"mf_count: must be >= 2, got {p.mf_count!r}")
    elif p.mf_count ** (2 * m) > MAX_RULES:
        problems.append(f"mf_count: mf_count^(2m) = {p.mf_count ** (2 * m)} rules exceeds the limit of "
                        f"{MAX_RULES} (each rule holds 2m + m^2 doubles, updated every step); "
                        f"got mf_count = {p.mf_count!r} with m = {m}")
    if not p.g_min > 0.0:
        problems.append(f"g_min: must be > 0, got {p.g_min!r}")
    if not p.g_max > p.g_min:
        problems.append(f"g_max: must be > g_min = {p.g_min!r}, got {p.g_max!r}")
    if not p.g_min <= p.g0 <= p.g_max:
        problems.append(f"g0: must lie in [g_min, g_max] = [{p.g_min!r}, {p.g_max!r}], got {p.g0!r}")
    if not p.w_offdiag_max >= 0.0:
        problems.append(f"w_offdiag_max: must be >= 0, got {p.w_offdiag_max!r}")
    elif not (m - 1) * p.w_offdiag_max < p.g_min:
        problems.append(f"w_offdiag_max: (m - 1) w_offdiag_max must be < g_min = {p.g_min!r} so that G_hat "
                        f"stays diagonally dominant, got {p.w_offdiag_max!r} with m = {m}")
    return problems


def reference_model_matrices(alpha1: float, alpha2: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A and B of the tracking-error dynamics (5) for m second-order subsystems.

    Parameters
    ----------
    alpha1, alpha2 : float
        Coefficients of h(s) = s^2 + alpha1 s + alpha2 (3), both > 0.
    m : int
        Number of subsystems (>= 1).

    Returns
    -------
    A : ndarray, shape (2m, 2m)
        Block diagonal with blocks [[0, 1], [-alpha2, -alpha1]].
    B : ndarray, shape (2m, m)
        Block diagonal with blocks [0, 1]^T.

    Raises
    ------
    ValueError
        If h(s) is not Hurwitz or m < 1.
    """
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
        raise ValueError(f"m: must be an integer >= 1, got {m!r}")
    if not (math.isfinite(alpha1) and math.isfinite(alpha2) and alpha1 > 0.0 and alpha2 > 0.0):
        raise ValueError(f"alpha1, alpha2: the reference model s^2 + alpha1 s + alpha2 is Hurwitz only for "
                         f"alpha1 > 0 and alpha2 > 0, got alpha1={alpha1!r}, alpha2={alpha2!r}")
    block = np.array([[0.0, 1.0], [-alpha2, -alpha1]])
    A = np.kron(np.eye(m), block)
    B = np.kron(np.eye(m), np.array([[0.0], [1.0]]))
    return A, B


def hurwitz_problem(coefficients) -> str | None:
    """Why h(s) = s^r + a_1 s^(r-1) + ... + a_r is not Hurwitz, or None when it is.

    The Routh-Hurwitz conditions for r <= 4, exact in the coefficients: r = 1, 2: every
    a_k > 0; r = 3: also a_1 a_2 > a_3; r = 4: also a_1 a_2 a_3 > a_3^2 + a_1^2 a_4.

    Parameters
    ----------
    coefficients : sequence of float
        (a_1, ..., a_r), 1 <= r <= 4: the ``reference_model`` of an output (3).

    Returns
    -------
    str or None
        The broken condition with the roots of h, or None.
    """
    a = [float(value) for value in coefficients]
    r = len(a)
    if not 1 <= r <= MAX_RELATIVE_DEGREE:
        return f"needs 1 to {MAX_RELATIVE_DEGREE} coefficients, got {r}"
    if not all(math.isfinite(value) for value in a):
        return f"coefficients must be finite, got {tuple(a)}"
    broken = None
    if not all(value > 0.0 for value in a):
        broken = "every coefficient > 0"
    elif r == 3 and not a[0] * a[1] > a[2]:
        broken = "alpha_1 alpha_2 > alpha_3"
    elif r == 4 and not a[0] * a[1] * a[2] > a[2] ** 2 + a[0] ** 2 * a[3]:
        broken = "alpha_1 alpha_2 alpha_3 > alpha_3^2 + alpha_1^2 alpha_4"
    if broken is None:
        return None
    roots = ", ".join(f"{root:.6g}" for root in np.roots([1.0, *a]))
    return (f"h(s) = s^{r} + ... with (alpha_1, ..., alpha_{r}) = {tuple(a)} is not Hurwitz "
            f"(Routh-Hurwitz: {broken}); its roots are {roots}")


def companion_matrices(reference_models) -> tuple[np.ndarray, np.ndarray]:
    """A and B of the tracking-error dynamics (5) for outputs of any relative degree.

    Parameters
    ----------
    reference_models : sequence of sequence of float
        Output i's (alpha_i1, ..., alpha_ir_i) of h_i(s) = s^r_i + alpha_i1 s^(r_i - 1) + ...
        + alpha_ir_i (3), 1 <= r_i <= 4, each h_i Hurwitz.

    Returns
    -------
    A : ndarray, shape (n, n), n = sum r_i
        Block diagonal; block i is the companion matrix of h_i: ones on the
        superdiagonal, last row [-alpha_ir_i, ..., -alpha_i1] (for r_i = 1, [[-alpha_i1]]).
    B : ndarray, shape (n, m)
        Block diagonal with blocks [0, ..., 0, 1]^T.

    Raises
    ------
    ValueError
        If an h_i is not Hurwitz (naming output i) or there is no output.

    Notes
    -----
    The last row is -Lambda_i^T: e_i^(r_i) = -Lambda_i^T e_i + (what the robust term and
    the approximation error add), i.e. h_i(d/dt) e_i = 0 when f and G are known.
    """
    models = [tuple(float(value) for value in model) for model in reference_models]
    if not models:
        raise ValueError("reference_models: need at least one output")
    for i, model in enumerate(models):
        problem = hurwitz_problem(model)
        if problem is not None:
            raise ValueError(f"reference_models[{i}]: {problem}")
    n, m = sum(map(len, models)), len(models)
    A, B = np.zeros((n, n)), np.zeros((n, m))
    start = 0
    for i, model in enumerate(models):
        r = len(model)
        block = np.eye(r, k=1)
        block[-1] = [-value for value in reversed(model)]
        A[start:start + r, start:start + r] = block
        B[start + r - 1, i] = 1.0
        start += r
    return A, B


@dataclass(frozen=True)
class RiccatiSolution:
    """Solution of the Riccati-like equation (29).

    Attributes
    ----------
    P : ndarray, shape (n, n)
        Symmetric positive semi-definite solution.
    residual : float
        Relative Frobenius residual of (29).
    method : str
        ``"lyapunov"`` (2 R^-1 - rho^-2 I = 0) or ``"care"``.
    """

    P: np.ndarray
    residual: float
    method: str


def solve_riccati_like(A, B, Q, R, rho: float) -> RiccatiSolution:
    """Solve (29): P A + A^T P + Q - P B (2 R^-1 - rho^-2 I) B^T P = 0 for P = P^T >= 0.

    Parameters
    ----------
    A : array_like, shape (n, n)
        Hurwitz error-dynamics matrix of (5).
    B : array_like, shape (n, m)
    Q : array_like, shape (n, n)
        Symmetric positive definite weight.
    R : array_like, shape (m, m)
        Symmetric positive definite weight of the robust term (25).
    rho : float
        Attenuation level, > 0.

    Returns
    -------
    RiccatiSolution

    Raises
    ------
    ValueError
        If condition (33), 2 R^-1 - rho^-2 I >= 0, is violated, if the inputs are
        malformed, or if the solution fails the residual (< 1e-9 relative),
        symmetry or semi-definiteness checks.

    Notes
    -----
    With M = 2 R^-1 - rho^-2 I = V diag(mu) V^T, the quadratic term is
    P B_M B_M^T P with B_M = B V_+ diag(sqrt(mu_+)) over the positive mu.  No
    positive mu (the paper's R = 2 rho^2 I) leaves the Lyapunov equation
    A^T P + P A + Q = 0; otherwise (29) is the CARE with input matrix B_M and
    unit input weight, i.e. R_eff = M^-1 when M is positive definite.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    Q = np.asarray(Q, dtype=float)
    R = np.asarray(R, dtype=float)
    n, m = B.shape
    if A.shape != (n, n) or Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"A, B, Q, R: inconsistent shapes {A.shape}, {B.shape}, {Q.shape}, {R.shape}")
    if not (math.isfinite(rho) and rho > 0.0):
        raise ValueError(f"rho: must be finite and > 0, got {rho!r}")
    if not np.allclose(R, R.T, rtol=1e-12, atol=0.0) or np.linalg.eigvalsh(R).min() <= 0.0:
        raise ValueError("R: must be symmetric positive definite")
    M = 2.0 * np.linalg.inv(R) - np.eye(m) / rho ** 2
    M = 0.5 * (M + M.T)
    mu, V = np.linalg.eigh(M)
    scale = max(np.abs(np.linalg.eigvalsh(2.0 * np.linalg.inv(R))).max(), 1.0 / rho ** 2)
    tolerance = _CONDITION_33_TOLERANCE * scale
    if mu.min() < -tolerance:
        raise ValueError(f"R, rho: condition (33), 2 R^-1 - rho^-2 I >= 0 (i.e. R <= 2 rho^2 I), is violated "
                         f"(smallest eigenvalue {mu.min():.6g}); (29) has no P >= 0 in general")
    positive = mu > tolerance
    if not positive.any():
        method = "lyapunov"
        P = solve_continuous_lyapunov(A.T, -Q)
        M = np.zeros((m, m))
    else:
        method = "care"
        B_M = B @ (V[:, positive] * np.sqrt(mu[positive]))
        import scipy.linalg  # only here: its import costs 0.15-0.2 s (fmu_src/compiled_linalg.py)
        P = scipy.linalg.solve_continuous_are(A, B_M, Q, np.eye(int(positive.sum())))
        M = (V[:, positive] * mu[positive]) @ V[:, positive].T
    asymmetry = np.linalg.norm(P - P.T) / max(np.linalg.norm(P), np.finfo(float).tiny)
    if not asymmetry < 1e-10:
        raise ValueError(f"P: solution of (29) is not symmetric (relative asymmetry {asymmetry:.3g})")
    P = 0.5 * (P + P.T)
    linear = P @ A + A.T @ P
    quadratic = P @ B @ M @ B.T @ P
    residual_matrix = linear + Q - quadratic
    denominator = np.linalg.norm(linear) + np.linalg.norm(Q) + np.linalg.norm(quadratic)
    residual = float(np.linalg.norm(residual_matrix) / denominator)
    if not residual < _RICCATI_RESIDUAL_LIMIT:
        raise ValueError(f"P: residual of (29) is {residual:.3g} (limit {_RICCATI_RESIDUAL_LIMIT:g}); "
                         f"the {method} solution is not accurate")
    smallest = np.linalg.eigvalsh(P).min()
    if smallest < -1e-10 * np.linalg.norm(P):
        raise ValueError(f"P: solution of (29) is not positive semi-definite (eigenvalue {smallest:.3g})")
    return RiccatiSolution(P=P, residual=residual, method=method)


def decoupled_indirect_control(g_hat, rhs, *, max_condition: float = 1e8) -> np.ndarray:
    """The indirect control through the decoupling network (11)-(14).

    u0 = D^-1 rhs (11), M = -(I + C^-1 D)^-1 (13), u = u0 + M u0 (12), with D
    the diagonal and C the off-diagonal part (14) of G_hat.  Algebraically this
    is G_hat^-1 rhs (15); it needs C invertible.

    Parameters
    ----------
    g_hat : array_like, shape (m, m)
        Estimated input gain G_hat.
    rhs : array_like, shape (m,)
        -f_hat + yd'' + Lambda^T e - u_r.
    max_condition : float
        Largest accepted condition number of C and of I + C^-1 D.

    Returns
    -------
    ndarray, shape (m,)

    Raises
    ------
    ValueError
        If C (the off-diagonal part) or I + C^-1 D is singular or badly conditioned.
    """
    g_hat = np.asarray(g_hat, dtype=float)
    rhs = np.asarray(rhs, dtype=float)
    D = np.diag(np.diag(g_hat))
    C = g_hat - D
    m = g_hat.shape[0]
    if np.linalg.cond(C) > max_condition:
        raise ValueError(f"g_hat: the off-diagonal part C of (14) is singular or badly conditioned "
                         f"(cond {np.linalg.cond(C):.3g} > {max_condition:g}); use the linear solve (15)")
    inner = np.eye(m) + np.linalg.solve(C, D)
    if np.linalg.cond(inner) > max_condition:
        raise ValueError("g_hat: I + C^-1 D of (13) is singular or badly conditioned; use the linear solve (15)")
    u0 = rhs / np.diag(g_hat)  # (11)
    decoupling = -np.linalg.inv(inner)  # (13)
    return u0 + decoupling @ u0  # (12)


#: Relative margin of the projection's bookkeeping for the rounding of norms and sums
#: (RNFCController._adapt): far above N eps for the largest rule grid allowed.
_BOUND_MARGIN = 1e-9
_GROWTH = 1.0 + _BOUND_MARGIN
#: the size from which OpenBLAS's ger (the parameter update) runs multi-threaded
_GER_THREAD_ENTRIES = 8192
#: the variables OpenBLAS reads for its number of threads, in the order it reads them
_OPENBLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def _openblas_single_threaded() -> bool:
    """Whether the process asked OpenBLAS for one thread (every rnfc-cosim command does,
    cosim/_entry.py); OpenBLAS reads the variables when it loads, so a later change makes this
    wrong, which costs time, never bits (the row blocks and one call compute the same)."""
    for name in _OPENBLAS_THREAD_VARIABLES:
        value = os.environ.get(name, "").strip()
        if value:
            return value == "1"
    return False


def _read_only(view: np.ndarray) -> np.ndarray:
    view.flags.writeable = False
    return view


def _is_second_order(relative_degree) -> bool:
    return relative_degree is None or all(r == 2 for r in relative_degree)


@functools.lru_cache(maxsize=None)
def sample_layout(m: int, relative_degree: tuple[int, ...] | None = None) -> dict[str, slice]:
    """Where each :class:`ControlOutput` field sits in the flat sample of :meth:`RNFCController.advance`.

    Parameters
    ----------
    m : int
        Number of outputs.
    relative_degree : tuple of int, optional
        (r_1, ..., r_m); None means every r_i = 2 (the classic constructor).

    Returns
    -------
    dict
        Field name -> slice, in the sample's order.

        With every r_i = 2 (the pendulum; ``sample_layout(2)``): u, u_direct, u_indirect,
        robust_term (m each), error (2m), yd, dyd, ddyd, f_hat (m each), g_hat (m^2, row by
        row), sliding (m); 11 m + m^2 values in all.

        Otherwise (n = sum r_i): u, u_direct, u_indirect, robust_term (m each), error (n,
        stacked like x), yd_stacked (n: yd_i, ..., yd_i^(r_i - 1) stacked like x), yd_r (m:
        yd_i^(r_i), the y_d^(r) of (15)), f_hat (m), g_hat (m^2, row by row), sliding (m);
        7 m + 2 n + m^2 values in all.

        In both, u is the applied (saturated) control; the computed one is
        lam u_direct + (1 - lam) u_indirect (17), and g_hat starts at 6 m + 2 n.
    """
    if _is_second_order(relative_degree):
        sizes = (("u", m), ("u_direct", m), ("u_indirect", m), ("robust_term", m), ("error", 2 * m),
                 ("yd", m), ("dyd", m), ("ddyd", m), ("f_hat", m), ("g_hat", m * m), ("sliding", m))
    else:
        if len(relative_degree) != m:
            raise ValueError(f"relative_degree: need {m} entries, got {relative_degree!r}")
        n = sum(relative_degree)
        sizes = (("u", m), ("u_direct", m), ("u_indirect", m), ("robust_term", m), ("error", n),
                 ("yd_stacked", n), ("yd_r", m), ("f_hat", m), ("g_hat", m * m), ("sliding", m))
    layout, start = {}, 0
    for name, size in sizes:
        layout[name] = slice(start, start + size)
        start += size
    return layout


@dataclass(frozen=True)
class ControlOutput:
    """What the controller computed at one (t, x).

    Attributes
    ----------
    u : ndarray, shape (m,)
        The applied control: (17), clipped to the saturation limits of a design that has
        them (units of the plant input, N for the pendulum).  The computed control is
        ``lam * u_direct + (1 - lam) * u_indirect``.
    u_direct : ndarray, shape (m,)
        u_D of (16).
    u_indirect : ndarray, shape (m,)
        u_I of (15), (20).
    robust_term : ndarray, shape (m,)
        u_r of (25).
    error : ndarray, shape (n,)
        e = yd - y stacked like x: [e1, e1', ..., em, em'] for r = 2 (rad, rad/s).
    yd : ndarray, shape (m,)
        The references yd_i.
    dyd, ddyd : ndarray, shape (m,), or None
        yd_i' and yd_i'' when every r_i = 2 (rad/s, rad/s^2); None otherwise (use
        yd_stacked and yd_r).
    f_hat : ndarray, shape (m,)
        Fuzzy estimate of f(x) (units of y^(r)).
    g_hat : ndarray, shape (m, m)
        Fuzzy estimate of G(x).
    sliding : ndarray, shape (m,)
        s = B^T P e, the error combination that drives (25)-(28).
    yd_stacked : ndarray, shape (n,)
        yd_i, ..., yd_i^(r_i - 1) stacked like x, so that error = yd_stacked - x.
    yd_r : ndarray, shape (m,)
        yd_i^(r_i): the y_d^(r) of (15) (ddyd when every r_i = 2).
    """

    u: np.ndarray
    u_direct: np.ndarray
    u_indirect: np.ndarray
    robust_term: np.ndarray
    error: np.ndarray
    yd: np.ndarray
    dyd: np.ndarray
    ddyd: np.ndarray
    f_hat: np.ndarray
    g_hat: np.ndarray
    sliding: np.ndarray
    yd_stacked: np.ndarray | None = None
    yd_r: np.ndarray | None = None

    @classmethod
    def from_sample(cls, sample, m: int, relative_degree: tuple[int, ...] | None = None) -> "ControlOutput":
        """The output as arrays, from the flat sample of :meth:`RNFCController.advance`.

        ``relative_degree`` as for :func:`sample_layout` (None: every r_i = 2).
        """
        layout = sample_layout(m, None if _is_second_order(relative_degree) else tuple(relative_degree))
        fields = {name: np.array(sample[part]) for name, part in layout.items()}
        fields["g_hat"] = fields["g_hat"].reshape(m, m)
        if "ddyd" in fields:
            stacked = np.empty(2 * m)
            stacked[0::2] = fields["yd"]
            stacked[1::2] = fields["dyd"]
            fields["yd_stacked"] = stacked
            fields["yd_r"] = fields["ddyd"].copy()
        else:
            starts = np.cumsum((0,) + tuple(relative_degree))[:-1]
            fields.update(yd=fields["yd_stacked"][starts], dyd=None, ddyd=None)
        return cls(**fields)


@dataclass(frozen=True)
class ParameterLayout:
    """Where theta, phi and w sit in the flat parameter vector of :meth:`RNFCController.pack_parameters`.

    The vector is the row-major flattening of a (2m + m^2, N) matrix whose rows
    are theta_1..theta_m, phi_1..phi_m, w_11, w_12, ..., w_mm.
    """

    m: int
    n_rules: int

    @property
    def rows(self) -> int:
        """Number of parameter rows, 2m + m^2."""
        return 2 * self.m + self.m * self.m

    @property
    def size(self) -> int:
        """Total number of adaptive parameters."""
        return self.rows * self.n_rules

    @property
    def theta(self) -> slice:
        return slice(0, self.m * self.n_rules)

    @property
    def phi(self) -> slice:
        return slice(self.m * self.n_rules, 2 * self.m * self.n_rules)

    @property
    def w(self) -> slice:
        return slice(2 * self.m * self.n_rules, self.size)


class RNFCController:
    """The RNFC with its adaptive parameters, stepped in sample-and-hold fashion.

    Two ways to make one: ``RNFCController(params, reference=...)``, the classic
    constructor (m outputs of relative degree 2 each, the same reference model and fuzzy
    sets for all, the default G_hat box, no saturation: the pendulum), and
    :meth:`from_design`, for any plant of the class (docs/model.md, "The controller for
    the class").

    Parameters
    ----------
    params : RNFCParameters
        Design parameters (validated again for the reference's m).
    reference : ReferenceTrajectory, optional
        Targets yd(t); the paper's when None.

    Attributes
    ----------
    m, n, n_rules : int
        Outputs, states (n = sum r_i; 2m for the classic constructor) and fuzzy rules N.
    relative_degree : tuple of int
        (r_1, ..., r_m).
    design : ControllerDesign or None
        The design of :meth:`from_design`; None for the classic constructor.
    phi, theta : ndarray, shape (m, N)
        Consequents of u_D and f_hat: read-only views into one parameter matrix.
        Assign a whole matrix with ``controller.phi = value``; a write that bypassed
        the setters would bypass the projection's bookkeeping.
    w : ndarray, shape (m, m, N)
        Consequents of G_hat.
    ise : ndarray, shape (m,)
        Running integrals of e_i^2 dt (units of y_i squared times s), the paper's
        figure 6 (a fresh array; ``ise_values`` gives them as floats).
    A, B, P : ndarray, shapes (n, n), (n, m), (n, n)
        The error dynamics (5) and the solution of (29).
    basis : FuzzyBasis
    n_steps : int
        Number of calls to :meth:`step`.
    n_saturated_steps : int
        Steps on which a control output was clipped (adaptation held on them).

    Notes
    -----
    Discretisation of :meth:`step` over [t, t + h]: the control is computed at
    (t, x) and held; the parameters take one explicit Euler step of (26)-(28)
    with the rates at (t, x), then are projected onto the bounded sets; the
    error integral adds h e(t)^2 (left rectangle rule).  Euler is consistent
    with the sample-and-hold: between samples the controller sees no new x.
    On a step where the saturation clipped a control output the parameters
    are held (docs/model.md, "Saturation").
    """

    def __init__(self, params: RNFCParameters = RNFCParameters(), *,
                 reference: ReferenceTrajectory | None = None):
        reference = ReferenceTrajectory.paper() if reference is None else reference
        m = reference.m
        params.check(m=m)
        grid = GaussianGrid.evenly_spaced(n_inputs=2 * m, count=params.mf_count, span=params.mf_span,
                                          width=params.mf_width)
        self._build(params, reference, grid=grid, reference_models=((params.alpha1, params.alpha2),) * m,
                    input_names=tuple(name for i in range(m) for name in (f"q{i + 1}", f"dq{i + 1}")),
                    design=None)

    @classmethod
    def from_design(cls, design: ControllerDesign) -> "RNFCController":
        """The controller of a design of the class (fmu_src.design), with its initial rules applied.

        The paper's design (:func:`classic_design`) gives the same controller, number for
        number, as the classic constructor, and takes its scalar path.

        Parameters
        ----------
        design : ControllerDesign
            Checked with :func:`check_design`.

        Returns
        -------
        RNFCController
            Its external reference (``reference=`` of :meth:`step`) is a sequence of m
            tuples, tuple i = (yd_i, yd_i', ..., yd_i^(r_i)).

        Raises
        ------
        ValueError
            The problems :func:`validate_design` finds.
        """
        check_design(design)
        grid = design_grid(design)
        controller = cls.__new__(cls)
        controller._build(design.gains, ReferenceTrajectory(tuple(o.reference for o in design.outputs)),
                          grid=grid, reference_models=tuple(tuple(o.reference_model) for o in design.outputs),
                          input_names=design.state_inputs, design=design)
        for rules in design.rules:
            index = rules.index[0] if rules.target in ("phi", "theta") else tuple(rules.index)
            controller.apply_rules(rules.target, index, rules.rules, default=rules.default)
        return controller

    def _build(self, params: RNFCParameters, reference: ReferenceTrajectory, *, grid: GaussianGrid,
               reference_models: tuple[tuple[float, ...], ...], input_names: tuple[str, ...],
               design: ControllerDesign | None) -> None:
        """Everything both constructors share; the inputs are already validated."""
        self.params = params
        self.reference = reference
        self.design = design
        m = reference.m
        self.m = m
        self.relative_degree = tuple(len(model) for model in reference_models)
        self.n = n = sum(self.relative_degree)
        self._input_names = tuple(input_names)
        # the classic constructor's external reference is (yd, dyd, ddyd); a design's is per output
        self._per_output_reference = design is not None
        self._second_order = all(r == 2 for r in self.relative_degree)
        self._layout_key = None if self._second_order else self.relative_degree
        # m = 2 with r = (2, 2): the whole control law as scalar float arithmetic (_sample)
        self._scalar_path = m == 2 and self._second_order
        self.basis = FuzzyBasis(grid)
        self.n_rules = self.basis.n_rules
        self.layout = ParameterLayout(m=m, n_rules=self.n_rules)

        self.A, self.B = companion_matrices(reference_models)
        self.Q = params.q_weight * np.eye(n)
        self.R = params.r_value * np.eye(m)
        self.riccati = solve_riccati_like(self.A, self.B, self.Q, self.R, params.rho)
        self.P = self.riccati.P
        starts = np.cumsum((0,) + self.relative_degree)[:-1]
        self._state_starts = starts.tolist()
        output_of_state = np.repeat(np.arange(m), self.relative_degree)
        order_of_state = np.arange(n) - starts[output_of_state]
        # Lambda_i^T e_i = alpha_ir e_i + alpha_i,r-1 e_i' + ... + alpha_i1 e_i^(r-1): the
        # coefficient of e_i^(k) is alpha_i,r-k (docs/model.md, "The controller for the class")
        self._lambda_map = np.zeros((m, n))
        for p, (i, k) in enumerate(zip(output_of_state.tolist(), order_of_state.tolist())):
            model = reference_models[i]
            self._lambda_map[i, p] = model[len(model) - 1 - k]
        # The signals of the general path: the reference values, then x.  Classic order:
        # (yd_1..yd_m, dyd_1..dyd_m, ddyd_1..ddyd_m); a design's: output after output,
        # (yd_i, ..., yd_i^(r_i)).  Where yd_i^(k) sits among them:
        if self._per_output_reference:
            def signal_of(i, k):
                return int(starts[i]) + i + k
        else:
            def signal_of(i, k):
                return k * m + i
        n_reference = n + m
        state_signals = [signal_of(i, k) for i, k in zip(output_of_state.tolist(), order_of_state.tolist())]
        top_signals = [signal_of(i, r) for i, r in enumerate(self.relative_degree)]
        if self._second_order:  # the sample holds yd, dyd, ddyd
            self._sample_reference = np.array([signal_of(i, k) for k in range(3) for i in range(m)])
        else:  # the sample holds yd_stacked, yd_r
            self._sample_reference = np.array(state_signals + top_signals)
        # signals -> [e (2), s = B^T P e, u_r (25), yd^(r) + Lambda^T e - u_r]
        to_error = np.zeros((n, n_reference + n))
        to_error[np.arange(n), state_signals] = 1.0
        to_error[:, n_reference:] = -np.eye(n)
        to_sliding = self.B.T @ self.P @ to_error
        to_robust = -to_sliding / params.r_value
        to_top = np.zeros((m, n_reference + n))
        to_top[np.arange(m), top_signals] = 1.0
        self._signal_map = np.vstack([to_error, to_sliding, to_robust,
                                      to_top + self._lambda_map @ to_error - to_robust])

        N = self.n_rules
        rows = self.layout.rows
        self._parameters = np.zeros((rows, N))
        self._w_flat = self._parameters[2 * m:]
        box = design.g_hat if design is not None else None
        self.g_hat_box = box
        if box is None:
            # the default box: diagonal dominance by construction (docs/model.md)
            self._w_flat.reshape(m, m, N)[np.arange(m), np.arange(m)] = params.g0
            diagonal = np.eye(m, dtype=bool).reshape(-1)
            lower = np.where(diagonal, params.g_min, -params.w_offdiag_max)
            upper = np.where(diagonal, params.g_max, params.w_offdiag_max)
            self._g0_inverse_abs = None
            self._box_rule = "w_ii in [g_min, g_max], |w_ij| <= w_offdiag_max (i != j)"
        else:
            # each w_ij,k in [G0_ij - T_ij, G0_ij + T_ij], rho(|G0^-1| T) < 1 (docs/model.md)
            nominal, tolerance = np.array(box.nominal, dtype=float), np.array(box.tolerance, dtype=float)
            self._w_flat[...] = nominal.reshape(-1, 1)
            lower, upper = (nominal - tolerance).reshape(-1), (nominal + tolerance).reshape(-1)
            self._g0 = nominal
            self._g0_inverse_abs = np.abs(np.linalg.inv(nominal))
            self._box_rule = "G0_ij - T_ij <= w_ij <= G0_ij + T_ij (the g_hat box)"
        self._w_lower = lower[:, None] * np.ones(N)
        self._w_upper = upper[:, None] * np.ones(N)
        self._row_bound_sq = np.concatenate([np.full(m, params.theta_max ** 2), np.full(m, params.phi_max ** 2)])
        self._smallest_row_bound_sq = float(self._row_bound_sq.min())
        self._ise = [0.0] * m
        self.n_steps = 0
        self.n_saturated_steps = 0
        self._last_x: list[float] | None = None

        # Saturation: (low, high) per control output, +-inf where unlimited; None: none at all
        saturation = design.saturation if design is not None else None
        if saturation is None or all(limits is None for limits in saturation):
            self._limits = None
        else:
            self._limits = tuple((-math.inf, math.inf) if limits is None else (float(limits[0]), float(limits[1]))
                                 for limits in saturation)
            self._limit_low = np.array([low for low, _ in self._limits])
            self._limit_high = np.array([high for _, high in self._limits])
        self._clipped = False  # scratch of _sample: did the last sample clip a control output

        # Constants of the per-step path as Python floats: for m = 2 the whole control
        # law is scalar work, and float arithmetic beats numpy calls on 2-vectors.
        self._sliding_gains = tuple(tuple(row) for row in (self.B.T @ self.P).tolist())  # s = B^T P e
        self._neg_inv_r = -1.0 / params.r_value  # u_r = -R^-1 s (25), R = r I
        # (alpha_i1, alpha_i2) per output, for the scalar path (r = 2)
        self._second_order_models = tuple(tuple(model) for model in reference_models) if self._second_order else None
        self._lam = params.lam
        self._gains = (params.alpha, params.beta, params.gamma)  # (26), (27), (28)
        self._error_offset = 4 * m  # where e sits in the sample (sample_layout)
        self._g_hat_offset = 6 * m + 2 * n

        # Per-step buffers: the matching degrees of the basis (xi = degrees * scale), the
        # estimates, the rate coefficients.  The degrees of the last step are kept for
        # diagnostics() by swapping two buffers, not by copying.
        self._xi = np.empty(N)
        self._last_xi = np.empty(N)
        self._scale = 1.0
        self._last_scale = 1.0
        self._estimates = np.empty(rows)
        self._coefficients = np.empty(rows)
        self._parameters_transposed = self._parameters.T
        probe = dger(0.0, np.zeros(N), np.zeros(rows), a=self._parameters_transposed,
                     overwrite_a=1)
        if not np.shares_memory(probe, self._parameters):
            raise RuntimeError("scipy.linalg.blas.dger did not update in place; the parameter update would be lost")
        # OpenBLAS runs ger on several threads from 8192 entries on; for a few thousand
        # entries that costs 3 to 100 times the work on a busy machine (a 625-rule, m = 3
        # controller took 1.1 ms a step).  Below that size per row, update in row blocks
        # that stay single-threaded; the arithmetic of each entry is the same either way.
        # Single-threaded, one call does it: at 6561 rules the eight row calls cost 15 % of a step.
        self._update_blocks = None
        if rows * N >= _GER_THREAD_ENTRIES and N < _GER_THREAD_ENTRIES and not _openblas_single_threaded():
            per_block = (_GER_THREAD_ENTRIES - 1) // N
            self._update_blocks = []
            for first in range(0, rows, per_block):
                target = self._parameters_transposed[:, first:first + per_block]
                coefficients = self._coefficients[first:first + per_block]
                probe = dger(0.0, np.zeros(N), np.zeros(coefficients.size), a=target, overwrite_a=1)
                if not np.shares_memory(probe, self._parameters):
                    raise RuntimeError("scipy.linalg.blas.dger did not update a row block in place")
                self._update_blocks.append((target, coefficients))
        self._row_sq = np.empty(2 * m)
        self._w_row_min = np.empty(m * m)
        self._w_row_max = np.empty(m * m)

        # Projection bookkeeping (see _adapt): the bounds per row as floats, and what one
        # step's rounding can add to a parameter's distance from its bound.
        self._row_bounds = [params.theta_max] * m + [params.phi_max] * m
        self._w_lower_rows = self._w_lower[:, 0].tolist()
        self._w_upper_rows = self._w_upper[:, 0].tolist()
        epsilon = float(np.finfo(float).eps)
        self._ball_rounding = 4.0 * epsilon * max(params.theta_max, params.phi_max)
        if box is None:
            self._box_rounding = 4.0 * epsilon * max(params.g_max, params.g_min, params.w_offdiag_max)
        else:
            self._box_rounding = 4.0 * epsilon * float(np.abs(np.concatenate((lower, upper))).max())
        self._invalidate_projection()

    # ----------------------------------------------------------- parameters
    @property
    def theta(self) -> np.ndarray:
        """Consequents of f_hat, shape (m, N): a read-only view; assign with ``controller.theta = value``."""
        return _read_only(self._parameters[:self.m])

    @theta.setter
    def theta(self, value):
        self._assign("theta", self._parameters[:self.m], value)

    @property
    def phi(self) -> np.ndarray:
        """Consequents of u_D, shape (m, N): a read-only view; assign with ``controller.phi = value``."""
        return _read_only(self._parameters[self.m:2 * self.m])

    @phi.setter
    def phi(self, value):
        self._assign("phi", self._parameters[self.m:2 * self.m], value)

    @property
    def w(self) -> np.ndarray:
        """Consequents of G_hat, shape (m, m, N): a read-only view; assign with ``controller.w = value``."""
        return _read_only(self._w_flat.reshape(self.m, self.m, self.n_rules))

    @w.setter
    def w(self, value):
        value = np.asarray(value, dtype=float)
        target = self._w_flat.reshape(self.m, self.m, self.n_rules)
        if value.shape == target.shape:
            flat = value.reshape(self.m * self.m, self.n_rules)
            if (flat < self._w_lower).any() or (flat > self._w_upper).any():
                if self.g_hat_box is None:
                    raise ValueError("w: w_ii must lie in [g_min, g_max] and |w_ij| <= w_offdiag_max (i != j), "
                                     "which keeps G_hat invertible")
                raise ValueError(f"w: must lie in its box, {self._box_rule}, which keeps G_hat invertible")
        self._assign("w", target, value)

    @property
    def ise(self) -> np.ndarray:
        """Running integrals of e_i^2 dt (rad^2 s), shape (m,): a fresh array."""
        return np.array(self._ise)

    @property
    def ise_values(self) -> tuple[float, ...]:
        """The same integrals as Python floats (for the per-step paths)."""
        return tuple(self._ise)

    def _assign(self, name, target, value):
        value = np.asarray(value, dtype=float)
        if value.shape != target.shape:
            raise ValueError(f"{name}: expected shape {target.shape}, got {value.shape}")
        if not np.isfinite(value).all():
            raise ValueError(f"{name}: must be finite")
        target[...] = value
        self._invalidate_projection()

    def _invalidate_projection(self) -> None:
        """The parameters changed outside a step: the next step projects exactly."""
        self._ball_slack = self._box_slack = -1.0
        self._ball_moved = self._box_moved = 0.0

    def input_names(self) -> tuple[str, ...]:
        """Names of the fuzzy inputs for rule tables, in the order of x.

        q1, dq1, q2, dq2, ... for the classic constructor; a design's ``state_inputs``.
        """
        return self._input_names

    def rule_table(self, rules: Sequence[str], *, default: float = 0.0) -> RuleTable:
        """A :class:`RuleTable` on this controller's grid; inputs named as :meth:`input_names` or x1, x2, ...."""
        return RuleTable(self.basis.grid, rules, input_names=self.input_names(), default=default)

    def apply_rules(self, target: str, index, rules: Sequence[str], *, default: float = 0.0) -> None:
        """Initialise one consequent vector from linguistic rules (7)-(8).

        Parameters
        ----------
        target : {"phi", "theta", "w"}
        index : int or (int, int)
            Output i (0-based) for phi/theta; (i, j) for w.
        rules : sequence of str
            E.g. ``["IF q1 is NB and dq1 is ZE THEN 2.5"]``; see :class:`RuleTable`.
        default : float
            Consequent of grid rules the rules do not cover.

        Raises
        ------
        ValueError
            Unknown target, index out of range, a malformed rule, or (for w) a
            consequent outside the projection box of w.
        """
        values = self.rule_table(rules, default=default).consequents()
        m = self.m
        if target in ("phi", "theta"):
            if not (isinstance(index, (int, np.integer)) and 0 <= index < m):
                raise ValueError(f"index: must be an output index in [0, {m}) for {target}, got {index!r}")
            self._parameters[(0 if target == "theta" else m) + index] = values
            self._invalidate_projection()
        elif target == "w":
            if not (isinstance(index, tuple) and len(index) == 2 and all(0 <= k < m for k in index)):
                raise ValueError(f"index: must be a pair (i, j) in [0, {m})^2 for w, got {index!r}")
            row = index[0] * m + index[1]
            if (values < self._w_lower[row]).any() or (values > self._w_upper[row]).any():
                raise ValueError(f"rules: consequents of w{index} must lie in "
                                 f"[{self._w_lower[row, 0]!r}, {self._w_upper[row, 0]!r}] ({self._box_rule})")
            self._w_flat[row] = values
            self._invalidate_projection()
        else:
            raise ValueError(f"target: must be 'phi', 'theta' or 'w', got {target!r}")

    def parameter_layout(self) -> ParameterLayout:
        """Layout of :meth:`pack_parameters`."""
        return self.layout

    def pack_parameters(self) -> np.ndarray:
        """theta, phi and w as one flat vector (a copy), shape (layout.size,)."""
        return self._parameters.reshape(-1).copy()

    def unpack_parameters(self, vector) -> None:
        """Load theta, phi and w from a flat vector of :meth:`pack_parameters` (no projection)."""
        vector = np.asarray(vector, dtype=float)
        if vector.shape != (self.layout.size,):
            raise ValueError(f"vector: expected shape ({self.layout.size},), got {vector.shape}")
        self._parameters.reshape(-1)[:] = vector
        self._invalidate_projection()

    # -------------------------------------------------------------- control
    def control(self, t: float, x, *, reference=None) -> ControlOutput:
        """The control at (t, x) with the current parameters; changes no state.

        Parameters
        ----------
        t : float
            Time (s).
        x : array_like, shape (n,)
            Plant state [y1, y1', ..., y1^(r1 - 1), ..., ym, ..., ym^(rm - 1)]: [q1, dq1, ..., qm, dqm]
            (rad, rad/s) for the pendulum.
        reference : optional
            An external reference replacing the internal trajectory: for the classic
            constructor a tuple (yd, dyd, ddyd) of 3 array_like of shape (m,); for a
            controller of :meth:`from_design`, a sequence of m tuples, tuple i =
            (yd_i, yd_i', ..., yd_i^(r_i)).

        Returns
        -------
        ControlOutput
        """
        return self._output(self._sample(t, self._state_values(x), reference))

    def control_sample(self, t: float, x, *, reference=None) -> tuple[float, ...]:
        """:meth:`control` as the flat sample of :meth:`advance` (Python floats); changes no state."""
        return self._sample(t, self._state_values(x), reference)

    def step(self, t: float, h: float, x, *, reference=None) -> ControlOutput:
        """Compute the control at (t, x), then advance parameters and ise over [t, t + h].

        Parameters
        ----------
        t : float
            Sample time (s).
        h : float
            Step length (s), > 0; the control is held over [t, t + h].
        x : array_like, shape (n,)
            Plant state at t, as for :meth:`control`.
        reference : optional
            External reference at t, as for :meth:`control`.

        Returns
        -------
        ControlOutput
            The output at (t, x), identical to ``control(t, x)`` before the step.

        Raises
        ------
        ValueError
            Non-positive or non-finite h, or non-finite x.
        FloatingPointError
            A non-finite control; the state is left unchanged.
        """
        return self._output(self.advance(t, h, x, reference=reference))

    def _output(self, sample) -> ControlOutput:
        return ControlOutput.from_sample(sample, self.m, self._layout_key)

    def advance(self, t: float, h: float, x, *, reference=None) -> tuple[float, ...]:
        """:meth:`step` for the per-step paths: the sample as Python floats, no arrays built.

        Same arguments, effect and errors as :meth:`step`.

        Returns
        -------
        tuple of float
            The values of the :class:`ControlOutput` that :meth:`step` returns, flat, in
            the order of ``sample_layout(m, relative_degree)`` (u, u_direct, u_indirect,
            robust_term, error, yd, dyd, ddyd, f_hat, g_hat row by row, sliding for
            every r_i = 2; see :func:`sample_layout` for other designs).  On a step
            where the saturation clipped a control output, the parameters are held.
        """
        if not (math.isfinite(h) and h > 0.0):
            raise ValueError(f"h: step length must be finite and > 0, got {h!r}")
        values = self._state_values(x)
        # the sum is the cheap test; an overflow of finite values is told apart element-wise
        if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):
            raise ValueError(f"x: must be finite, got {values}")
        sample = self._sample(t, values, reference)
        m = self.m
        if not math.isfinite(sum(sample[:m])):
            raise FloatingPointError(f"t = {t!r}: non-finite control u = {list(sample[:m])}; state kept")
        if self._clipped:
            # the laws would read the saturation's effect as parameter error: hold them
            # (docs/model.md, "Saturation")
            self.n_saturated_steps += 1
        elif self.params.adaptation:
            self._adapt(h, sample)
        ise = self._ise
        offset = self._error_offset
        for i, start in enumerate(self._state_starts):  # m terms, not rules; left rectangle rule
            e_i = sample[offset + start]
            ise[i] += h * e_i * e_i
        # the degrees just used become the last step's (for diagnostics); the other buffer is scratch
        self._xi, self._last_xi = self._last_xi, self._xi
        self._last_scale = self._scale
        self._last_x = values
        self.n_steps += 1
        return sample

    def _state_values(self, x) -> list[float]:
        """x as a list of n Python floats, or ValueError naming the shape."""
        n = self.n
        if isinstance(x, (list, tuple)) and len(x) == n:
            return [float(value) for value in x]
        array = np.asarray(x, dtype=float)
        if array.shape != (n,):
            raise ValueError(f"x: expected shape ({n},), got {array.shape}")
        return array.tolist()

    def _reference_values(self, reference) -> tuple[float, ...]:
        """An external reference as the signals of the reference, checked for shape.

        Classic: (yd, dyd, ddyd) as 3m floats in that order.  A design's m tuples:
        output after output, except on the scalar path, which takes the classic order.
        """
        if self._per_output_reference:
            return self._per_output_reference_values(reference)
        if len(reference) != 3:
            raise ValueError("reference: expected a tuple (yd, dyd, ddyd)")
        flat = []
        for name, value in zip(("yd", "dyd", "ddyd"), reference):
            array = np.asarray(value, dtype=float)
            if array.shape != (self.m,):
                raise ValueError(f"reference: {name} must have shape ({self.m},), got {array.shape}")
            flat.extend(array.tolist())
        return tuple(flat)

    def _per_output_reference_values(self, reference) -> tuple[float, ...]:
        m = self.m
        if len(reference) != m:
            raise ValueError(f"reference: expected {m} tuples (yd_i, ..., yd_i^(r_i)), one per output, "
                             f"got {len(reference)}")
        flat = []
        for i, (values, r) in enumerate(zip(reference, self.relative_degree)):
            array = np.asarray(values, dtype=float)
            if array.shape != (r + 1,):
                raise ValueError(f"reference[{i}]: output {self._output_name(i)!r} has relative degree {r} and "
                                 f"needs (yd, ..., yd^({r})), {r + 1} values, got shape {array.shape}")
            flat.extend(array.tolist())
        if self._scalar_path:  # (yd1, dyd1, ddyd1, yd2, ...) -> (yd1, yd2, dyd1, dyd2, ddyd1, ddyd2)
            return tuple(flat[0::3] + flat[1::3] + flat[2::3])
        return tuple(flat)

    def _output_name(self, i: int) -> str:
        return self.design.outputs[i].name if self.design is not None else f"q{i + 1}"

    def _sample(self, t: float, x: list[float], reference) -> tuple[float, ...]:
        """Everything the control law computes at (t, x), flat as :func:`sample_layout`.

        Writes only scratch: the degrees into ``_xi``, the estimates, and ``_scale``
        (xi = degrees * scale).
        """
        if not self._scalar_path:
            return self._sample_general(t, x, reference)
        q1, dq1, q2, dq2 = x
        if reference is None:
            yd1, yd2, dyd1, dyd2, ddyd1, ddyd2 = self.reference.evaluate_flat(t)
        else:
            yd1, yd2, dyd1, dyd2, ddyd1, ddyd2 = self._reference_values(reference)
        e1 = yd1 - q1  # e = yd - y (2)
        de1 = dyd1 - dq1
        e2 = yd2 - q2
        de2 = dyd2 - dq2
        (k11, k12, k13, k14), (k21, k22, k23, k24) = self._sliding_gains
        s1 = k11 * e1 + k12 * de1 + k13 * e2 + k14 * de2  # s = B^T P e
        s2 = k21 * e1 + k22 * de1 + k23 * e2 + k24 * de2
        ur1 = s1 * self._neg_inv_r  # (25)
        ur2 = s2 * self._neg_inv_r
        # One product with the stacked (8, N) parameter matrix gives f_hat, phi xi and G_hat.
        scale = 1.0 / self.basis.matching_degrees(x, self._xi)
        self._scale = scale
        f1, f2, p1, p2, a, b, c, d = np.dot(self._parameters, self._xi, out=self._estimates).tolist()
        f1 *= scale
        f2 *= scale
        p1 *= scale
        p2 *= scale
        a *= scale
        b *= scale
        c *= scale
        d *= scale
        (alpha11, alpha12), (alpha21, alpha22) = self._second_order_models
        r1 = ddyd1 + alpha12 * e1 + alpha11 * de1 - ur1 - f1  # bracket of (15), (20)
        r2 = ddyd2 + alpha22 * e2 + alpha21 * de2 - ur2 - f2
        det = a * d - b * c  # != 0: the projection keeps G_hat invertible
        ui1 = (d * r1 - b * r2) / det  # (15)
        ui2 = (a * r2 - c * r1) / det
        ud1 = p1 - (d * ur1 - b * ur2) / det  # (16)
        ud2 = p2 - (a * ur2 - c * ur1) / det
        lam = self._lam
        u1 = lam * ud1 + (1.0 - lam) * ui1  # (17)
        u2 = lam * ud2 + (1.0 - lam) * ui2
        if self._limits is not None:  # saturation: u is the applied control
            (low1, high1), (low2, high2) = self._limits
            clipped = False
            if u1 < low1:
                u1, clipped = low1, True
            elif u1 > high1:
                u1, clipped = high1, True
            if u2 < low2:
                u2, clipped = low2, True
            elif u2 > high2:
                u2, clipped = high2, True
            self._clipped = clipped
        return (u1, u2, ud1, ud2, ui1, ui2, ur1, ur2, e1, de1, e2, de2, yd1, yd2, dyd1, dyd2,
                ddyd1, ddyd2, f1, f2, a, b, c, d, s1, s2)

    def _sample_general(self, t: float, x: list[float], reference) -> tuple[float, ...]:
        """:meth:`_sample` for any m, with numpy vectors and a linear solve of (15)-(16)."""
        m, n = self.m, self.n
        if reference is not None:
            flat = self._reference_values(reference)
        elif self._per_output_reference:
            flat = self.reference.derivatives_flat(t, self.relative_degree)
        else:
            flat = self.reference.evaluate_flat(t)
        signals = np.array(flat + tuple(x))
        # One matvec gives e (2), s = B^T P e, u_r (25) and yd'' + Lambda^T e - u_r.
        linear = self._signal_map @ signals
        error = linear[:n]
        sliding = linear[n:n + m]
        robust_term = linear[n + m:n + 2 * m]
        scale = 1.0 / self.basis.matching_degrees(x, self._xi)
        self._scale = scale
        estimates = np.dot(self._parameters, self._xi, out=self._estimates) * scale
        f_hat = estimates[:m]
        g_hat = estimates[2 * m:].reshape(m, m)
        rhs = linear[n + 2 * m:] - f_hat  # bracket of (15), (20)
        solved = np.linalg.solve(g_hat, np.column_stack([rhs, robust_term]))
        u_indirect = solved[:, 0]  # (15)
        u_direct = estimates[m:2 * m] - solved[:, 1]  # (16)
        u = self._lam * u_direct + (1.0 - self._lam) * u_indirect  # (17)
        if self._limits is not None:  # saturation: u is the applied control
            self._clipped = bool((u < self._limit_low).any() or (u > self._limit_high).any())
            u = np.minimum(np.maximum(u, self._limit_low), self._limit_high)
        return tuple(np.concatenate((u, u_direct, u_indirect, robust_term, error, signals[self._sample_reference],
                                     f_hat, estimates[2 * m:], sliding)).tolist())

    def _rate_coefficients(self, sliding, g_flat, u_indirect) -> list[float]:
        """Per-row coefficients c with d(parameters)/dt = c xi^T, laws (26)-(28).

        Parameters
        ----------
        sliding, g_flat, u_indirect : sequence of float
            s = B^T P e (m), G_hat row by row (m^2) and u_I (m) of the sample.

        Returns
        -------
        list of float, length 2m + m^2
            In the row order of the parameter matrix (theta, phi, w).
        """
        alpha, beta, gamma = self._gains
        if self.m == 2:
            s0, s1 = sliding
            a, b, c, d = g_flat
            u0, u1 = u_indirect
            return [-beta * s0, -beta * s1,  # (27)
                    alpha * (a * s0 + c * s1), alpha * (b * s0 + d * s1),  # (26), (G_hat^T s)_i
                    -gamma * s0 * u0, -gamma * s0 * u1,  # (28)
                    -gamma * s1 * u0, -gamma * s1 * u1]
        m = self.m
        s = np.array(sliding)
        g_hat = np.array(g_flat).reshape(m, m)
        # K = B G_hat: k_i^T P e = (G_hat^T s)_i
        return np.concatenate((-beta * s, alpha * (g_hat.T @ s),  # (27), (26)
                               np.multiply.outer(s * -gamma, np.array(u_indirect)).ravel())).tolist()  # (28)

    def _adapt(self, h: float, sample: tuple[float, ...]) -> None:
        """One explicit Euler step of (26)-(28) at the sample, then the projection (21)-(23).

        The projection is exact, as if applied after every step, but it costs nothing
        while no parameter can have left its set.  Since the last exact projection, a
        row of phi or theta has moved by at most the sum of h |c_r| ||xi|| and an entry
        of w by the sum of h |c_r| max xi (c from :meth:`_rate_coefficients`), with
        ||xi||^2 <= max xi <= min(1, 1 / sum of degrees) because xi is a convex weight
        vector of degrees <= 1.  While that movement, plus what rounding can add, stays
        below the distance to the bounds measured at the last exact projection, every
        parameter is provably inside its set and the projection would change nothing.
        """
        m = self.m
        g_hat = self._g_hat_offset
        coefficients = self._rate_coefficients(sample[-m:], sample[g_hat:g_hat + m * m],
                                                sample[2 * m:3 * m])
        self._coefficients[:] = coefficients
        scale = self._scale
        # Explicit Euler, parameters += h c xi^T with xi = degrees * scale: a BLAS rank-1
        # update in place (dger on the Fortran-ordered transpose of the C-ordered matrix).
        if self._update_blocks is None:
            dger(h * scale, self._xi, self._coefficients, a=self._parameters_transposed, overwrite_a=1)
        else:
            for target, block in self._update_blocks:
                dger(h * scale, self._xi, block, a=target, overwrite_a=1)
        peak = (scale if scale < 1.0 else 1.0) * _GROWTH  # bound on every xi_k
        self._ball_moved += h * max(map(abs, coefficients[:2 * m])) * math.sqrt(peak) + self._ball_rounding
        if self._ball_moved > self._ball_slack:
            self._project_balls()
        self._box_moved += h * max(map(abs, coefficients[2 * m:])) * peak + self._box_rounding
        if self._box_moved > self._box_slack:
            self._project_box()

    def _project_balls(self) -> None:
        """Each row of theta and phi onto its Euclidean ball ((21)-(22)); measures the slack left."""
        m = self.m
        rows = self._parameters[:2 * m]
        row_sq = np.einsum("ij,ij->i", rows, rows, out=self._row_sq).tolist()
        if max(row_sq) > self._smallest_row_bound_sq:
            outside = self._row_sq > self._row_bound_sq
            if outside.any():
                scale = np.sqrt(self._row_bound_sq[outside] / self._row_sq[outside])
                rows[outside] *= scale[:, None]
                row_sq = np.einsum("ij,ij->i", rows, rows, out=self._row_sq).tolist()
        # the margin covers the rounding of the norms themselves (relative N eps)
        self._ball_slack = min(bound * (1.0 - _BOUND_MARGIN) - math.sqrt(sq) * (1.0 + _BOUND_MARGIN)
                               for bound, sq in zip(self._row_bounds, row_sq))
        self._ball_moved = 0.0

    def _project_box(self) -> None:
        """w onto its box ((23)), which keeps G_hat invertible; measures the slack left."""
        w = self._w_flat
        lows = np.minimum.reduce(w, axis=1, out=self._w_row_min).tolist()
        highs = np.maximum.reduce(w, axis=1, out=self._w_row_max).tolist()
        lower, upper = self._w_lower_rows, self._w_upper_rows
        if any(map(float.__lt__, lows, lower)) or any(map(float.__gt__, highs, upper)):
            np.maximum(w, self._w_lower, out=w)
            np.minimum(w, self._w_upper, out=w)
            lows = np.minimum.reduce(w, axis=1, out=self._w_row_min).tolist()
            highs = np.maximum.reduce(w, axis=1, out=self._w_row_max).tolist()
        self._box_slack = min(min(low - bottom, top - high)
                              for low, high, bottom, top in zip(lows, highs, lower, upper)) - self._box_rounding
        self._box_moved = 0.0

    def parameter_rates(self, out: ControlOutput, x) -> np.ndarray:
        """Rates (26)-(28) at (out, x) under the continuous projection, flat as :meth:`pack_parameters`.

        A rate that would leave the bounded set at its boundary loses its
        outward part: the radial component for a phi/theta row on its sphere,
        the component for a w entry on its box face.  Zeros when adaptation is off.

        Parameters
        ----------
        out : ControlOutput
            The control computed at (t, x) with the current parameters.
        x : array_like, shape (n,)

        Returns
        -------
        ndarray, shape (layout.size,)
        """
        if not self.params.adaptation:
            return np.zeros(self.layout.size)
        m = self.m
        xi = self.basis.evaluate(np.asarray(x, dtype=float))
        coefficients = np.array(self._rate_coefficients(out.sliding.tolist(), out.g_hat.ravel().tolist(),
                                                        out.u_indirect.tolist()))
        rates = coefficients[:, None] * xi[None, :]
        rows = self._parameters[:2 * m]
        row_sq = np.einsum("ij,ij->i", rows, rows)
        radial = np.einsum("ij,ij->i", rows, rates[:2 * m])
        on_sphere = (row_sq >= self._row_bound_sq * (1.0 - 1e-12)) & (radial > 0.0)
        if on_sphere.any():
            rates[:2 * m][on_sphere] -= (radial[on_sphere] / row_sq[on_sphere])[:, None] * rows[on_sphere]
        w_rates = rates[2 * m:]
        w_rates[(self._w_flat <= self._w_lower) & (w_rates < 0.0)] = 0.0
        w_rates[(self._w_flat >= self._w_upper) & (w_rates > 0.0)] = 0.0
        return rates.reshape(-1)

    def indirect_control_decoupling(self, t: float, x, *, reference=None,
                                    max_condition: float = 1e8) -> np.ndarray:
        """u_I at (t, x) through the decoupling network (11)-(14) instead of the solve (15).

        Same inputs as :meth:`control`; see :func:`decoupled_indirect_control`.

        Returns
        -------
        ndarray, shape (m,)
        """
        out = self.control(t, x, reference=reference)
        rhs = out.yd_r - out.f_hat + self._lambda_map @ out.error - out.robust_term
        return decoupled_indirect_control(out.g_hat, rhs, max_condition=max_condition)

    # ---------------------------------------------------------- diagnostics
    def g_hat_margin(self, x) -> float:
        """How far G_hat(x) is from singular, by the rule of its box; > 0 means invertible.

        The default box: the diagonal-dominance margin min_i (g_ii - sum_{j != i} |g_ij|).
        A ``g_hat`` box (G0, T): 1 - rho(|G0^-1| |G_hat(x) - G0|), > 0 by the argument of
        docs/model.md, "The G_hat box".

        Parameters
        ----------
        x : array_like, shape (n,)
        """
        return self._margin(self._w_flat @ self.basis.evaluate(np.asarray(x, dtype=float)))

    def _margin(self, g_flat: np.ndarray) -> float:
        if self._g0_inverse_abs is not None:
            deviation = np.abs(g_flat.reshape(self.m, self.m) - self._g0)
            return float(1.0 - np.abs(np.linalg.eigvals(self._g0_inverse_abs @ deviation)).max())
        if self.m == 2:
            a, b, c, d = g_flat.tolist()
            return min(a - abs(b), d - abs(c))
        g_hat = g_flat.reshape(self.m, self.m)
        diagonal = np.diag(g_hat)
        return float((2.0 * diagonal - np.abs(g_hat).sum(axis=1)).min())

    def diagnostics(self, *, x=None) -> dict[str, float]:
        """Parameter norms and the G_hat margin.

        Parameters
        ----------
        x : array_like, shape (n,), optional
            Where to evaluate the margin; default the x of the last :meth:`step`
            (the origin before any step).  Uses the current (updated) parameters.

        Returns
        -------
        dict
            ``phi_norm``, ``theta_norm``, ``w_norm`` (Frobenius), ``g_hat_margin``
            (:meth:`g_hat_margin`) and ``saturated_steps`` (steps with adaptation held).
        """
        if x is not None:
            g_flat = self._w_flat @ self.basis.evaluate(np.asarray(x, dtype=float))
        elif self._last_x is not None:
            # the degrees at the last stepped x, kept by advance(); np.dot and the product in place
            # give the bits of (W @ xi) * scale with fewer numpy calls (read at every recorded row)
            g_flat = np.dot(self._w_flat, self._last_xi)
            g_flat *= self._last_scale
        else:
            g_flat = self._w_flat @ self.basis.evaluate(np.zeros(self.n))
        m = self.m
        row_sq = np.einsum("ij,ij->i", self._parameters, self._parameters).tolist()
        return {
            "phi_norm": math.sqrt(sum(row_sq[m:2 * m])),
            "theta_norm": math.sqrt(sum(row_sq[:m])),
            "w_norm": math.sqrt(sum(row_sq[2 * m:])),
            "g_hat_margin": self._margin(g_flat),
            "saturated_steps": float(self.n_saturated_steps),
        }

    # ---------------------------------------------------------------- state
    def get_state(self) -> dict:
        """All internal state as JSON-safe built-ins (floats round-trip exactly through json)."""
        return {
            "format": _STATE_FORMAT,
            "m": self.m,
            "relative_degree": list(self.relative_degree),
            "n_rules": self.n_rules,
            "parameters": self._parameters.tolist(),
            "ise": list(self._ise),
            "n_steps": self.n_steps,
            "n_saturated_steps": self.n_saturated_steps,
            "last_x": None if self._last_x is None else list(self._last_x),
        }

    def set_state(self, state: dict) -> None:
        """Restore a state from :meth:`get_state` (same m, relative degrees and rule count).

        A state without ``relative_degree`` (written before the class was supported) is
        one of every r_i = 2.
        """
        if state.get("format") != _STATE_FORMAT:
            raise ValueError(f"state: expected format {_STATE_FORMAT!r}, got {state.get('format')!r}")
        if state.get("m") != self.m or state.get("n_rules") != self.n_rules:
            raise ValueError(f"state: made for m={state.get('m')}, n_rules={state.get('n_rules')}; this "
                             f"controller has m={self.m}, n_rules={self.n_rules}")
        degrees = state.get("relative_degree", [2] * self.m)
        if list(degrees) != list(self.relative_degree):
            raise ValueError(f"state: made for relative degrees {list(degrees)}; this controller has "
                             f"{list(self.relative_degree)}")
        saturated = state.get("n_saturated_steps", 0)
        if isinstance(saturated, bool) or not isinstance(saturated, int) or saturated < 0:
            raise ValueError(f"state: n_saturated_steps must be an integer >= 0, got {saturated!r}")
        parameters = np.asarray(state["parameters"], dtype=float)
        ise = np.asarray(state["ise"], dtype=float)
        if parameters.shape != self._parameters.shape or ise.shape != (self.m,):
            raise ValueError("state: parameters or ise have the wrong shape")
        if not (np.isfinite(parameters).all() and np.isfinite(ise).all()):
            raise ValueError("state: parameters and ise must be finite")
        last_x = state.get("last_x")
        if last_x is not None:
            last_x = np.asarray(last_x, dtype=float)
            if last_x.shape != (self.n,) or not np.isfinite(last_x).all():
                raise ValueError(f"state: last_x must be {self.n} finite values")
            last_x = last_x.tolist()
        self._parameters[...] = parameters
        self._invalidate_projection()
        self._ise = ise.tolist()
        self.n_steps = int(state["n_steps"])
        self.n_saturated_steps = saturated
        self._last_x = last_x
        if last_x is not None:
            self._last_scale = 1.0 / self.basis.matching_degrees(last_x, self._last_xi)


# ------------------------------------------------------------------ designs of the class
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_POSITIONAL_NAME = re.compile(r"x([0-9]+)\Z", re.IGNORECASE)
#: a G0 whose condition number reaches this counts as singular
_NOMINAL_CONDITION_LIMIT = 1e12
#: fields of RNFCParameters a design does not use (outputs give the reference models and the sets)
_DESIGN_UNUSED = ("alpha1", "alpha2", "mf_count", "mf_span", "mf_width")
#: ... nor, with a g_hat box, the default box
_DEFAULT_BOX_FIELDS = ("g0", "g_min", "g_max", "w_offdiag_max")


def design_grid(design: ControllerDesign) -> GaussianGrid:
    """The fuzzy sets of a (valid) design: input j has count_j centres evenly spaced in [-span_j, span_j]."""
    premises = [sets for output in design.outputs for sets in output.premise]
    return GaussianGrid(
        centres=tuple(tuple(float(c) for c in np.linspace(-sets.span, sets.span, int(sets.count)))
                      for sets in premises),
        widths=tuple((float(sets.width),) * int(sets.count) for sets in premises))


def _is_integer(value) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def _matrix(value, m: int):
    """value as a finite (m, m) float array, or the reason it is not one."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        return None, f"must be an {m} x {m} matrix of numbers, got {value!r}"
    if array.shape != (m, m):
        return None, f"must be {m} x {m} (m = {m} outputs), got shape {array.shape}"
    if not np.isfinite(array).all():
        return None, f"entries must be finite, got {array.tolist()}"
    return array, None


def validate_design(design: ControllerDesign) -> list[str]:
    """Problems with a controller design of the class, one message per broken rule.

    Parameters
    ----------
    design : ControllerDesign

    Returns
    -------
    list of str
        Each message starts with the field (``outputs[1].reference_model``, ``g_hat.nominal``,
        ``gains.rho``, ...), names the output where there is one, and states the rule;
        empty when the design is valid.

    Notes
    -----
    The rules: plain-identifier names, unique over the outputs and their state inputs;
    r_i in 1..4; one reference-model coefficient and one premise set per state input;
    h_i Hurwitz; set counts integers >= 2, spans and widths finite and > 0; at most
    MAX_RULES rules; the gains valid for m outputs (the default box's rules only without
    ``g_hat``); a ``g_hat`` box with G0 invertible, T >= 0 and rho(|G0^-1| T) < 1;
    saturation limits finite with low < high, one entry per control output; initial rules
    with a known target, an index in range, parsable text and, for w, consequents in the box.
    """
    if not isinstance(design, ControllerDesign):
        return [f"design: must be a ControllerDesign, got {type(design).__name__}"]
    problems: list[str] = []
    if not isinstance(design.name, str) or not _IDENTIFIER.match(design.name):
        problems.append(f"name: must be a plain identifier (letters, digits, _; not starting with a digit), "
                        f"got {design.name!r}")
    outputs = design.outputs
    if not isinstance(outputs, (tuple, list)) or not outputs:
        return problems + [f"outputs: need at least one OutputDesign, got {outputs!r}"]
    if not all(isinstance(output, OutputDesign) for output in outputs):
        return problems + ["outputs: every entry must be an OutputDesign"]
    m = len(outputs)
    shape_ok = True
    owner: dict[str, int] = {}
    for i, output in enumerate(outputs):
        where = f"outputs[{i}]"
        label = f"output {output.name!r}"
        if not isinstance(output.name, str) or not _IDENTIFIER.match(output.name):
            problems.append(f"{where}.name: must be a plain identifier (letters, digits, _; not starting "
                            f"with a digit), got {output.name!r}")
            shape_ok = False
        r = output.relative_degree
        if not _is_integer(r) or not 1 <= r <= MAX_RELATIVE_DEGREE:
            problems.append(f"{where}.relative_degree ({label}): must be an integer in 1..{MAX_RELATIVE_DEGREE}, "
                            f"got {r!r}")
            shape_ok = False
            continue
        if isinstance(output.name, str) and _IDENTIFIER.match(output.name):
            for name in output.state_inputs:
                key = name.lower()  # rule texts match names case-insensitively
                if key in owner:
                    problems.append(f"{where}.name ({label}): its state input {name!r} is also a state input "
                                    f"of outputs[{owner[key]}] ({outputs[owner[key]].name!r}); names must be "
                                    f"unique, case-insensitively")
                    shape_ok = False
                else:
                    owner[key] = i
        model = output.reference_model
        try:
            coefficients = tuple(float(value) for value in model)
        except (TypeError, ValueError):
            problems.append(f"{where}.reference_model ({label}): must be {r} numbers, got {model!r}")
            shape_ok = False
            coefficients = None
        if coefficients is not None:
            if len(coefficients) != r:
                problems.append(f"{where}.reference_model ({label}): needs r = {r} coefficients "
                                f"(alpha_1, ..., alpha_{r}) of h(s) = s^{r} + alpha_1 s^{r - 1} + ..., got "
                                f"{len(coefficients)}")
                shape_ok = False
            else:
                problem = hurwitz_problem(coefficients)
                if problem is not None:
                    problems.append(f"{where}.reference_model ({label}): {problem}")
                    shape_ok = False
        premise = output.premise
        if not isinstance(premise, (tuple, list)) or len(premise) != r:
            problems.append(f"{where}.premise ({label}): needs one PremiseSets per state input "
                            f"({', '.join(output.state_inputs)}), {r} in all, got {premise!r}")
            shape_ok = False
        else:
            for k, sets in enumerate(premise):
                field_name = f"{where}.premise[{k}]"
                about = f"input {output.state_inputs[k]!r}"
                if not isinstance(sets, PremiseSets):
                    problems.append(f"{field_name} ({about}): must be a PremiseSets, got {sets!r}")
                    shape_ok = False
                    continue
                if not _is_integer(sets.count) or sets.count < 2:
                    problems.append(f"{field_name}.count ({about}): must be an integer >= 2, got {sets.count!r}")
                    shape_ok = False
                for name in ("span", "width"):
                    value = getattr(sets, name)
                    number = float(value) if isinstance(value, (int, float, np.integer, np.floating)) \
                        and not isinstance(value, bool) else math.nan
                    if not (math.isfinite(number) and number > 0.0):
                        problems.append(f"{field_name}.{name} ({about}): must be finite and > 0, got {value!r}")
                        shape_ok = False
                    elif name == "width" and not _SQUARE_RANGE[0] <= number <= _SQUARE_RANGE[1]:
                        problems.append(f"{field_name}.width ({about}): must lie in [{_SQUARE_RANGE[0]:g}, "
                                        f"{_SQUARE_RANGE[1]:g}] so that width^-2 is a finite double, got {value!r}")
                        shape_ok = False
        if not isinstance(output.reference, Sinusoid):
            problems.append(f"{where}.reference ({label}): must be a Sinusoid, got {output.reference!r}")
            shape_ok = False
    if shape_ok:
        # positional names x1..xn always reach input k in rules; a state input may take only its own
        for position, name in enumerate(design.state_inputs):
            match = _POSITIONAL_NAME.match(name)
            if match and int(match.group(1)) != position + 1:
                problems.append(f"outputs: state input {name!r} is input {position + 1} of x, but rule texts "
                                f"read x<k> as input k; name it otherwise or put it at position "
                                f"{match.group(1)}")
                shape_ok = False
        if shape_ok and design.n_rules > MAX_RULES:
            problems.append(f"outputs: the rule grid has {design.n_rules} rules (set counts "
                            f"{' x '.join(map(str, design.set_counts))}), over the limit of {MAX_RULES} "
                            f"(each rule holds 2m + m^2 doubles, updated every step)")
            shape_ok = False

    box = design.g_hat
    if box is not None and not isinstance(box, GHatBox):
        problems.append(f"g_hat: must be a GHatBox or None, got {box!r}")
        box = None
    gains = design.gains
    if not isinstance(gains, RNFCParameters):
        problems.append(f"gains: must be an RNFCParameters, got {type(gains).__name__}")
        gains = None
    else:
        ignore = _DESIGN_UNUSED + (_DEFAULT_BOX_FIELDS if design.g_hat is not None else ())
        problems.extend(f"gains.{problem}" for problem in validate_rnfc_parameters(gains, m=m, ignore=ignore))

    lower = upper = None
    if box is not None:
        nominal, problem = _matrix(box.nominal, m)
        if problem:
            problems.append(f"g_hat.nominal: G0 {problem}")
        tolerance, problem = _matrix(box.tolerance, m)
        if problem:
            problems.append(f"g_hat.tolerance: T {problem}")
        elif (tolerance < 0.0).any():
            problems.append(f"g_hat.tolerance: every T_ij must be >= 0, got {tolerance.tolist()}")
            tolerance = None
        if nominal is not None:
            condition = np.linalg.cond(nominal)
            if not condition < _NOMINAL_CONDITION_LIMIT:
                problems.append(f"g_hat.nominal: G0 must be invertible, got {nominal.tolist()} "
                                f"(condition number {condition:.3g} >= {_NOMINAL_CONDITION_LIMIT:g})")
                nominal = None
        if nominal is not None and tolerance is not None:
            radius = float(np.abs(np.linalg.eigvals(np.abs(np.linalg.inv(nominal)) @ tolerance)).max())
            if not radius < 1.0:
                problems.append(f"g_hat: the box G0 +- T keeps G_hat(x) invertible for every x only when the "
                                f"spectral radius rho(|G0^-1| T) < 1 (docs/model.md, 'The G_hat box'); "
                                f"got rho = {radius:.6g}")
            else:
                lower, upper = nominal - tolerance, nominal + tolerance
    elif gains is not None and not validate_rnfc_parameters(gains, m=m, ignore=_DESIGN_UNUSED):
        diagonal = np.eye(m, dtype=bool)
        lower = np.where(diagonal, gains.g_min, -gains.w_offdiag_max)
        upper = np.where(diagonal, gains.g_max, gains.w_offdiag_max)

    saturation = design.saturation
    if saturation is not None:
        if not isinstance(saturation, (tuple, list)) or len(saturation) != m:
            problems.append(f"saturation: needs one entry (low, high) or None per control output "
                            f"(m = {m}), got {saturation!r}")
        else:
            for j, limits in enumerate(saturation):
                if limits is None:
                    continue
                try:
                    low, high = (float(value) for value in limits)
                except (TypeError, ValueError):
                    problems.append(f"saturation[{j}]: must be (low, high) or None, got {limits!r}")
                    continue
                if not (math.isfinite(low) and math.isfinite(high)):
                    problems.append(f"saturation[{j}]: low and high must be finite, got {tuple(limits)!r}")
                elif not low < high:
                    problems.append(f"saturation[{j}]: needs low < high, got low = {low!r}, high = {high!r}")

    rules = design.rules
    if not isinstance(rules, (tuple, list)):
        problems.append(f"rules: must be a sequence of InitialRules, got {rules!r}")
        rules = ()
    grid = design_grid(design) if shape_ok else None
    for k, entry in enumerate(rules):
        where = f"rules[{k}]"
        if not isinstance(entry, InitialRules):
            problems.append(f"{where}: must be an InitialRules, got {entry!r}")
            continue
        index = entry.index
        if entry.target not in ("phi", "theta", "w"):
            problems.append(f"{where}.target: must be 'phi', 'theta' or 'w', got {entry.target!r}")
            continue
        size = 2 if entry.target == "w" else 1
        if (not isinstance(index, (tuple, list)) or len(index) != size
                or not all(_is_integer(value) and 0 <= value < m for value in index)):
            shape = "(i, j)" if size == 2 else "(i,)"
            problems.append(f"{where}.index: {entry.target} needs {shape} with 0-based indexes in [0, {m}), "
                            f"got {index!r}")
            continue
        if not (isinstance(entry.default, (int, float, np.integer, np.floating))
                and not isinstance(entry.default, bool) and math.isfinite(entry.default)):
            problems.append(f"{where}.default: must be a finite number, got {entry.default!r}")
            continue
        if isinstance(entry.rules, str) or not isinstance(entry.rules, (tuple, list)):
            problems.append(f"{where}.rules: must be a sequence of rule texts, got {entry.rules!r}")
            continue
        if grid is None:
            continue  # the outputs are broken: the rules cannot be read
        try:
            table = RuleTable(grid, entry.rules, input_names=design.state_inputs, default=float(entry.default))
        except ValueError as error:
            problems.append(f"{where}.rules: {error}")
            continue
        if entry.target == "w" and lower is not None:
            i, j = index
            values = table.consequents()
            if (values < lower[i, j]).any() or (values > upper[i, j]).any():
                problems.append(f"{where}.rules: the consequents of w[{i}][{j}] must lie in its box "
                                f"[{lower[i, j]!r}, {upper[i, j]!r}] (found {values.min()!r} .. "
                                f"{values.max()!r}); outside it G_hat may be singular")
    return problems


def check_design(design: ControllerDesign) -> None:
    """Raise ValueError with the problems :func:`validate_design` finds (all of them, joined by '; ')."""
    problems = validate_design(design)
    if problems:
        raise ValueError("; ".join(problems))


def classic_design(params: RNFCParameters = RNFCParameters(), *, reference: ReferenceTrajectory | None = None,
                   name: str = "RNFCController") -> ControllerDesign:
    """The design equal to ``RNFCController(params, reference=reference)``: m outputs q1..qm of r = 2.

    With the defaults, the paper's design: m = 2, r = (2, 2), h_i(s) = s^2 + 2 s + 1,
    5 sets in [-0.4, 0.4] with sigma 1 on q1, dq1, q2, dq2, the paper's targets.

    Parameters
    ----------
    params : RNFCParameters
        Gains; alpha1, alpha2 and mf_* become every output's reference model and sets.
    reference : ReferenceTrajectory, optional
        The targets (m of them); the paper's when None.
    name : str
        The design's name.
    """
    reference = ReferenceTrajectory.paper() if reference is None else reference
    sets = PremiseSets(count=params.mf_count, span=params.mf_span, width=params.mf_width)
    outputs = tuple(OutputDesign(name=f"q{i + 1}", relative_degree=2,
                                 reference_model=(params.alpha1, params.alpha2), premise=(sets, sets),
                                 reference=component, unit="rad")
                    for i, component in enumerate(reference.components))
    return ControllerDesign(name=name, outputs=outputs, gains=params)
