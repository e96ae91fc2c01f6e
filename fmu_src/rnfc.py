"""The robust neuro-fuzzy controller (RNFC) of Lin & Chen, sections 2, 4 and 5.

Control law (docs/model.md, "The controller"), with e = yd - y and x = [y1, y1', ..., ym, ym']::

    xi = basis(x)                         fuzzy basis (10), shared by f_hat, G_hat and u_D
    f_hat = theta xi,  G_hat = w xi       fuzzy descriptions of f and G
    s = B^T P e                           P from the Riccati-like equation (29)
    u_r = -R^-1 s                         (25)
    u_I = G_hat^-1 [-f_hat + yd'' + Lambda^T e - u_r]     (15), (20)
    u_D = phi xi - G_hat^-1 u_r           (16)
    u = lam u_D + (1 - lam) u_I           (17)

Adaptive laws, with K = B G_hat standing in for the unknown B G (docs/model.md)::

    phi_i'  =  alpha (G_hat^T s)_i xi     (26)
    theta_i' = -beta s_i xi               (27)
    w_ij'   = -gamma s_i u_I,j xi         (28)

followed by projection onto bounded sets ((21)-(23)): each row of phi and
theta onto a Euclidean ball, and w onto a box with w_ii in [g_min, g_max] and
|w_ij| <= w_offdiag_max.  Since xi is a convex weight vector, that box keeps
G_hat(x) strictly diagonally dominant, hence invertible, for every x.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
import scipy.linalg
from scipy.linalg.blas import dger

from .fuzzy import FuzzyBasis, GaussianGrid, RuleTable
from .reference import ReferenceTrajectory

__all__ = [
    "RNFCParameters", "validate_rnfc_parameters", "reference_model_matrices", "RiccatiSolution",
    "solve_riccati_like", "ControlOutput", "ParameterLayout", "RNFCController",
    "decoupled_indirect_control", "sample_layout",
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


def validate_rnfc_parameters(params: RNFCParameters, *, m: int = 2) -> list[str]:
    """Problems with ``params`` for a controller of ``m`` outputs, one message per broken rule.

    Parameters
    ----------
    params : RNFCParameters
    m : int
        Number of outputs (the rule on w_offdiag_max depends on it).

    Returns
    -------
    list of str
        Each message starts with the parameter's name; empty when all rules hold.
    """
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
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
        M = np.zeros((m, m))
    else:
        method = "care"
        B_M = B @ (V[:, positive] * np.sqrt(mu[positive]))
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


def _read_only(view: np.ndarray) -> np.ndarray:
    view.flags.writeable = False
    return view


@functools.lru_cache(maxsize=None)
def sample_layout(m: int) -> dict[str, slice]:
    """Where each :class:`ControlOutput` field sits in the flat sample of :meth:`RNFCController.advance`.

    Parameters
    ----------
    m : int
        Number of outputs.

    Returns
    -------
    dict
        Field name -> slice, in the sample's order: u, u_direct, u_indirect,
        robust_term (m each), error (2m), yd, dyd, ddyd, f_hat (m each), g_hat (m^2,
        row by row), sliding (m); 11 m + m^2 values in all.
    """
    sizes = (("u", m), ("u_direct", m), ("u_indirect", m), ("robust_term", m), ("error", 2 * m),
             ("yd", m), ("dyd", m), ("ddyd", m), ("f_hat", m), ("g_hat", m * m), ("sliding", m))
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
        Control (17) (units of the plant input, N for the pendulum).
    u_direct : ndarray, shape (m,)
        u_D of (16).
    u_indirect : ndarray, shape (m,)
        u_I of (15), (20).
    robust_term : ndarray, shape (m,)
        u_r of (25).
    error : ndarray, shape (2m,)
        e = [e1, e1', ..., em, em'] = yd - y (rad, rad/s).
    yd, dyd, ddyd : ndarray, shape (m,)
        Reference and its derivatives (rad, rad/s, rad/s^2).
    f_hat : ndarray, shape (m,)
        Fuzzy estimate of f(x) (rad/s^2).
    g_hat : ndarray, shape (m, m)
        Fuzzy estimate of G(x).
    sliding : ndarray, shape (m,)
        s = B^T P e, the error combination that drives (25)-(28).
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

    @classmethod
    def from_sample(cls, sample, m: int) -> "ControlOutput":
        """The output as arrays, from the flat sample of :meth:`RNFCController.advance`."""
        fields = {name: np.array(sample[part]) for name, part in sample_layout(m).items()}
        fields["g_hat"] = fields["g_hat"].reshape(m, m)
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

    Parameters
    ----------
    params : RNFCParameters
        Design parameters (validated again for the reference's m).
    reference : ReferenceTrajectory, optional
        Targets yd(t); the paper's when None.

    Attributes
    ----------
    m, n, n_rules : int
        Outputs, states (2m) and fuzzy rules N.
    phi, theta : ndarray, shape (m, N)
        Consequents of u_D and f_hat: read-only views into one parameter matrix.
        Assign a whole matrix with ``controller.phi = value``; a write that bypassed
        the setters would bypass the projection's bookkeeping.
    w : ndarray, shape (m, m, N)
        Consequents of G_hat.
    ise : ndarray, shape (m,)
        Running integrals of e_i^2 dt (rad^2 s), the paper's figure 6 (a fresh array;
        ``ise_values`` gives them as floats).
    P : ndarray, shape (2m, 2m)
        Solution of (29).
    basis : FuzzyBasis
    n_steps : int
        Number of calls to :meth:`step`.

    Notes
    -----
    Discretisation of :meth:`step` over [t, t + h]: the control is computed at
    (t, x) and held; the parameters take one explicit Euler step of (26)-(28)
    with the rates at (t, x), then are projected onto the bounded sets; the
    error integral adds h e(t)^2 (left rectangle rule).  Euler is consistent
    with the sample-and-hold: between samples the controller sees no new x.
    """

    def __init__(self, params: RNFCParameters = RNFCParameters(), *,
                 reference: ReferenceTrajectory | None = None):
        self.params = params
        self.reference = ReferenceTrajectory.paper() if reference is None else reference
        m = self.reference.m
        params.check(m=m)
        self.m = m
        self.n = 2 * m
        grid = GaussianGrid.evenly_spaced(n_inputs=self.n, count=params.mf_count, span=params.mf_span,
                                          width=params.mf_width)
        self.basis = FuzzyBasis(grid)
        self.n_rules = self.basis.n_rules
        self.layout = ParameterLayout(m=m, n_rules=self.n_rules)

        self.A, self.B = reference_model_matrices(params.alpha1, params.alpha2, m)
        self.Q = params.q_weight * np.eye(self.n)
        self.R = params.r_value * np.eye(m)
        self.riccati = solve_riccati_like(self.A, self.B, self.Q, self.R, params.rho)
        self.P = self.riccati.P
        n = self.n
        positions, velocities = 2 * np.arange(m), 2 * np.arange(m) + 1
        # Lambda^T e = alpha2 e_i + alpha1 e_i' (docs/model.md, "The controller").
        self._lambda_map = np.zeros((m, n))
        self._lambda_map[np.arange(m), positions] = params.alpha2
        self._lambda_map[np.arange(m), velocities] = params.alpha1
        # signals = [yd, dyd, ddyd, x] -> [e (2), s = B^T P e, u_r (25), yd'' + Lambda^T e - u_r]
        to_error = np.zeros((n, 3 * m + n))
        to_error[positions, np.arange(m)] = 1.0
        to_error[velocities, m + np.arange(m)] = 1.0
        to_error[:, 3 * m:] = -np.eye(n)
        to_sliding = self.B.T @ self.P @ to_error
        to_robust = -to_sliding / params.r_value
        to_ddyd = np.zeros((m, 3 * m + n))
        to_ddyd[:, 2 * m:3 * m] = np.eye(m)
        self._signal_map = np.vstack([to_error, to_sliding, to_robust,
                                      to_ddyd + self._lambda_map @ to_error - to_robust])

        N = self.n_rules
        rows = self.layout.rows
        self._parameters = np.zeros((rows, N))
        self._w_flat = self._parameters[2 * m:]
        self._w_flat.reshape(m, m, N)[np.arange(m), np.arange(m)] = params.g0
        diagonal = np.eye(m, dtype=bool).reshape(-1)
        self._w_lower = np.where(diagonal, params.g_min, -params.w_offdiag_max)[:, None] * np.ones(N)
        self._w_upper = np.where(diagonal, params.g_max, params.w_offdiag_max)[:, None] * np.ones(N)
        self._row_bound_sq = np.concatenate([np.full(m, params.theta_max ** 2), np.full(m, params.phi_max ** 2)])
        self._smallest_row_bound_sq = float(self._row_bound_sq.min())
        self._ise = [0.0] * m
        self.n_steps = 0
        self._last_x: list[float] | None = None

        # Constants of the per-step path as Python floats: for m = 2 the whole control
        # law is scalar work, and float arithmetic beats numpy calls on 2-vectors.
        self._sliding_gains = tuple(tuple(row) for row in (self.B.T @ self.P).tolist())  # s = B^T P e
        self._neg_inv_r = -1.0 / params.r_value  # u_r = -R^-1 s (25), R = r I
        self._alpha1, self._alpha2 = params.alpha1, params.alpha2
        self._lam = params.lam
        self._gains = (params.alpha, params.beta, params.gamma)  # (26), (27), (28)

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
        self._box_rounding = 4.0 * epsilon * max(params.g_max, params.g_min, params.w_offdiag_max)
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
                raise ValueError("w: w_ii must lie in [g_min, g_max] and |w_ij| <= w_offdiag_max (i != j), "
                                 "which keeps G_hat invertible")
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
        """Names of the fuzzy inputs for rule tables: q1, dq1, q2, dq2, ... (x = [y1, y1', ...])."""
        return tuple(name for i in range(self.m) for name in (f"q{i + 1}", f"dq{i + 1}"))

    def rule_table(self, rules: Sequence[str], *, default: float = 0.0) -> RuleTable:
        """A :class:`RuleTable` on this controller's grid; inputs named q1, dq1, ... or x1, x2, ...."""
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
                                 f"[{self._w_lower[row, 0]}, {self._w_upper[row, 0]}] (g_min/g_max/w_offdiag_max)")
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
        x : array_like, shape (2m,)
            Plant state [q1, dq1, ..., qm, dqm] (rad, rad/s).
        reference : tuple of 3 array_like of shape (m,), optional
            (yd, dyd, ddyd) replacing the internal trajectory (an external reference).

        Returns
        -------
        ControlOutput
        """
        return ControlOutput.from_sample(self._sample(t, self._state_values(x), reference), self.m)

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
        x : array_like, shape (2m,)
            Plant state at t (rad, rad/s).
        reference : tuple of 3 array_like of shape (m,), optional
            External (yd, dyd, ddyd) at t.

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
        return ControlOutput.from_sample(self.advance(t, h, x, reference=reference), self.m)

    def advance(self, t: float, h: float, x, *, reference=None) -> tuple[float, ...]:
        """:meth:`step` for the per-step paths: the sample as Python floats, no arrays built.

        Same arguments, effect and errors as :meth:`step`.

        Returns
        -------
        tuple of float
            The values of the :class:`ControlOutput` that :meth:`step` returns, flat, in
            the order of :func:`sample_layout` (u, u_direct, u_indirect, robust_term,
            error, yd, dyd, ddyd, f_hat, g_hat row by row, sliding).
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
        if self.params.adaptation:
            self._adapt(h, sample)
        ise = self._ise
        for i in range(m):  # m terms, not rules; left rectangle rule
            e_i = sample[4 * m + 2 * i]
            ise[i] += h * e_i * e_i
        # the degrees just used become the last step's (for diagnostics); the other buffer is scratch
        self._xi, self._last_xi = self._last_xi, self._xi
        self._last_scale = self._scale
        self._last_x = values
        self.n_steps += 1
        return sample

    def _state_values(self, x) -> list[float]:
        """x as a list of 2m Python floats, or ValueError naming the shape."""
        n = self.n
        if isinstance(x, (list, tuple)) and len(x) == n:
            return [float(value) for value in x]
        array = np.asarray(x, dtype=float)
        if array.shape != (n,):
            raise ValueError(f"x: expected shape ({n},), got {array.shape}")
        return array.tolist()

    def _reference_values(self, reference) -> tuple[float, ...]:
        """An external (yd, dyd, ddyd) as 3m floats, checked like the internal one."""
        if len(reference) != 3:
            raise ValueError("reference: expected a tuple (yd, dyd, ddyd)")
        flat = []
        for name, value in zip(("yd", "dyd", "ddyd"), reference):
            array = np.asarray(value, dtype=float)
            if array.shape != (self.m,):
                raise ValueError(f"reference: {name} must have shape ({self.m},), got {array.shape}")
            flat.extend(array.tolist())
        return tuple(flat)

    def _sample(self, t: float, x: list[float], reference) -> tuple[float, ...]:
        """Everything the control law computes at (t, x), flat as :func:`sample_layout`.

        Writes only scratch: the degrees into ``_xi``, the estimates, and ``_scale``
        (xi = degrees * scale).
        """
        if self.m != 2:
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
        alpha1, alpha2 = self._alpha1, self._alpha2
        r1 = ddyd1 + alpha2 * e1 + alpha1 * de1 - ur1 - f1  # bracket of (15), (20)
        r2 = ddyd2 + alpha2 * e2 + alpha1 * de2 - ur2 - f2
        det = a * d - b * c  # > 0: the projection keeps G_hat diagonally dominant
        ui1 = (d * r1 - b * r2) / det  # (15)
        ui2 = (a * r2 - c * r1) / det
        ud1 = p1 - (d * ur1 - b * ur2) / det  # (16)
        ud2 = p2 - (a * ur2 - c * ur1) / det
        lam = self._lam
        u1 = lam * ud1 + (1.0 - lam) * ui1  # (17)
        u2 = lam * ud2 + (1.0 - lam) * ui2
        return (u1, u2, ud1, ud2, ui1, ui2, ur1, ur2, e1, de1, e2, de2, yd1, yd2, dyd1, dyd2,
                ddyd1, ddyd2, f1, f2, a, b, c, d, s1, s2)

    def _sample_general(self, t: float, x: list[float], reference) -> tuple[float, ...]:
        """:meth:`_sample` for any m, with numpy vectors and a linear solve of (15)-(16)."""
        m, n = self.m, self.n
        flat = self.reference.evaluate_flat(t) if reference is None else self._reference_values(reference)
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
        return tuple(np.concatenate((u, u_direct, u_indirect, robust_term, error, signals[:3 * m], f_hat,
                                     estimates[2 * m:], sliding)).tolist())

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
        coefficients = self._rate_coefficients(sample[-m:], sample[10 * m:10 * m + m * m],
                                                sample[2 * m:3 * m])
        self._coefficients[:] = coefficients
        scale = self._scale
        # Explicit Euler, parameters += h c xi^T with xi = degrees * scale: a BLAS rank-1
        # update in place (dger on the Fortran-ordered transpose of the C-ordered matrix).
        dger(h * scale, self._xi, self._coefficients, a=self._parameters_transposed, overwrite_a=1)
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
        x : array_like, shape (2m,)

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
        rhs = out.ddyd - out.f_hat + self._lambda_map @ out.error - out.robust_term
        return decoupled_indirect_control(out.g_hat, rhs, max_condition=max_condition)

    # ---------------------------------------------------------- diagnostics
    def g_hat_margin(self, x) -> float:
        """Diagonal-dominance margin min_i (g_ii - sum_{j != i} |g_ij|) of G_hat(x); > 0 means invertible."""
        return self._margin(self._w_flat @ self.basis.evaluate(np.asarray(x, dtype=float)))

    def _margin(self, g_flat: np.ndarray) -> float:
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
        x : array_like, shape (2m,), optional
            Where to evaluate the margin; default the x of the last :meth:`step`
            (the origin before any step).  Uses the current (updated) parameters.

        Returns
        -------
        dict
            ``phi_norm``, ``theta_norm``, ``w_norm`` (Frobenius) and ``g_hat_margin``.
        """
        if x is not None:
            g_flat = self._w_flat @ self.basis.evaluate(np.asarray(x, dtype=float))
        elif self._last_x is not None:
            # the degrees at the last stepped x, kept by advance()
            g_flat = (self._w_flat @ self._last_xi) * self._last_scale
        else:
            g_flat = self._w_flat @ self.basis.evaluate(np.zeros(self.n))
        m = self.m
        row_sq = np.einsum("ij,ij->i", self._parameters, self._parameters).tolist()
        return {
            "phi_norm": math.sqrt(sum(row_sq[m:2 * m])),
            "theta_norm": math.sqrt(sum(row_sq[:m])),
            "w_norm": math.sqrt(sum(row_sq[2 * m:])),
            "g_hat_margin": self._margin(g_flat),
        }

    # ---------------------------------------------------------------- state
    def get_state(self) -> dict:
        """All internal state as JSON-safe built-ins (floats round-trip exactly through json)."""
        return {
            "format": _STATE_FORMAT,
            "m": self.m,
            "n_rules": self.n_rules,
            "parameters": self._parameters.tolist(),
            "ise": list(self._ise),
            "n_steps": self.n_steps,
            "last_x": None if self._last_x is None else list(self._last_x),
        }

    def set_state(self, state: dict) -> None:
        """Restore a state from :meth:`get_state` (same m and rule count)."""
        if state.get("format") != _STATE_FORMAT:
            raise ValueError(f"state: expected format {_STATE_FORMAT!r}, got {state.get('format')!r}")
        if state.get("m") != self.m or state.get("n_rules") != self.n_rules:
            raise ValueError(f"state: made for m={state.get('m')}, n_rules={state.get('n_rules')}; this "
                             f"controller has m={self.m}, n_rules={self.n_rules}")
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
        self._last_x = last_x
        if last_x is not None:
            self._last_scale = 1.0 / self.basis.matching_degrees(last_x, self._last_xi)
