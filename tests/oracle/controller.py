"""The oracle's RNFC: the controller of sections 3-5 written out rule by rule, for m = 2.

Nothing is shared with :mod:`fmu_src.rnfc` or :mod:`fmu_src.fuzzy`: no Kronecker product,
no matrices, no BLAS.  The fuzzy system is evaluated rule by rule, the 2 x 2 algebra of
(11)-(17) by explicit formulas, the laws (26)-(28) and the projection entry by entry.

Conventions (those of the model document (docs/model.md)):

* x = [q1, dq1, q2, dq2] is the fuzzy input; e = yd - y, so e = [yd1 - q1, yd1' - dq1,
  yd2 - q2, yd2' - dq2];
* the rule grid holds every combination (k1, k2, k3, k4) of one set per input, numbered
  row-major (k1 most significant); set k on every input is exp(-0.5 ((x - c_k) / sigma)^2)
  with c_k evenly spaced in [-mf_span, mf_span];
* Lambda^T e of subsystem i is alpha2 e_i + alpha1 e_i';
* R = 2 rho^2 I, the paper's choice, which turns (29) into the Lyapunov equation
  A^T P + P A + Q = 0; with A_i = [[0, 1], [-alpha2, -alpha1]] and Q = q I its 2 x 2 blocks
  are solved by hand below;
* K = B G_hat stands in for the unknown B G in (26);
* one step over [t, t + h]: control at (t, x) held; one explicit Euler step of (26)-(28) with
  the rates at (t, x); projection; ise_i += h e_i(t)^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class OracleDesign:
    """Design parameters as plain numbers; the defaults are the paper's set-up and the FMU's defaults.

    Parameters
    ----------
    rho : float
        Attenuation level of (29); R = 2 rho^2 I.
    lam : float
        lambda of (17).
    alpha, beta, gamma : float
        Gains of (26), (27), (28).
    q_weight : float
        Q = q_weight I in (29).
    alpha1, alpha2 : float
        h(s) = s^2 + alpha1 s + alpha2.
    mf_count, mf_span, mf_width : int, float, float
        Sets per input, outermost centre, standard deviation.
    g0 : float
        Initial w_ii; phi, theta and w_ij (i != j) start at 0.
    g_min, g_max, w_offdiag_max : float
        Box of the projection on w: g_min <= w_ii <= g_max, |w_ij| <= w_offdiag_max.
    phi_max, theta_max : float
        Euclidean bound on each row phi_i, theta_i.
    """

    rho: float = 0.04
    lam: float = 0.5
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.01
    q_weight: float = 10.0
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


def paper_reference(t: float) -> tuple[list[float], list[float], list[float]]:
    """The section 6 targets yd1 = (pi/15) sin t, yd2 = (pi/10) cos t, with their derivatives."""
    a1, a2 = math.pi / 15.0, math.pi / 10.0
    yd = [a1 * math.sin(t), a2 * math.cos(t)]
    dyd = [a1 * math.cos(t), -a2 * math.sin(t)]
    ddyd = [-a1 * math.sin(t), -a2 * math.cos(t)]
    return yd, dyd, ddyd


def lyapunov_block(alpha1: float, alpha2: float, q: float) -> tuple[float, float, float]:
    """(p11, p12, p22) of one 2 x 2 block of P: A^T P + P A + q I = 0, A = [[0, 1], [-alpha2, -alpha1]].

    Entry by entry: (1,1) q - 2 alpha2 p12 = 0; (2,2) q + 2 (p12 - alpha1 p22) = 0;
    (1,2) p11 - alpha1 p12 - alpha2 p22 = 0.
    """
    p12 = q / (2.0 * alpha2)
    p22 = (p12 + 0.5 * q) / alpha1
    p11 = alpha1 * p12 + alpha2 * p22
    return p11, p12, p22


def rule_indices(count: int) -> list[tuple[int, int, int, int]]:
    """Set indices (k1, k2, k3, k4) of every rule (7), in rule order (row-major)."""
    rules = []
    for k1 in range(count):
        for k2 in range(count):
            for k3 in range(count):
                for k4 in range(count):
                    rules.append((k1, k2, k3, k4))
    return rules


def fuzzy_basis(design: OracleDesign, x) -> list[float]:
    """xi_l(x) of (10): the matching degree of rule l (product inference) over the sum of all of them."""
    count = design.mf_count
    centres = [-design.mf_span + k * (2.0 * design.mf_span / (count - 1)) for k in range(count)]
    sigma = design.mf_width
    membership = [[math.exp(-0.5 * ((x[i] - centres[k]) / sigma) ** 2) for k in range(count)]
                  for i in range(4)]
    matching = []
    for k1, k2, k3, k4 in rule_indices(count):
        matching.append(membership[0][k1] * membership[1][k2] * membership[2][k3] * membership[3][k4])
    total = 0.0
    for value in matching:
        total += value
    return [value / total for value in matching]


def fuzzy_output(consequents, xi) -> float:
    """(8)-(9): sum over the rules of consequent centre times basis value."""
    total = 0.0
    for c, x in zip(consequents, xi):
        total += c * x
    return total


def indirect_control_by_decoupling(g11, g12, g21, g22, v1, v2) -> tuple[float, float]:
    """u_I through the decoupling network (11)-(14), written out for m = 2.

    D = diag(g11, g22), C = [[0, g12], [g21, 0]], u0 = D^-1 v (11),
    M = -(I + C^-1 D)^-1 (13), u = u0 + M u0 (12).  Needs g12, g21 != 0.
    """
    u01, u02 = v1 / g11, v2 / g22  # (11)
    # C^-1 = [[0, 1/g21], [1/g12, 0]], so C^-1 D = [[0, g22/g21], [g11/g12, 0]]
    i11, i12, i21, i22 = 1.0, g22 / g21, g11 / g12, 1.0  # I + C^-1 D
    det = i11 * i22 - i12 * i21
    m11, m12, m21, m22 = -i22 / det, i12 / det, i21 / det, -i11 / det  # (13)
    return u01 + m11 * u01 + m12 * u02, u02 + m21 * u01 + m22 * u02  # (12)


class OracleController:
    """The RNFC's state (phi, theta, w, ise as nested lists) and its sample-and-hold step.

    Parameters
    ----------
    design : OracleDesign
    reference : callable, optional
        t -> (yd, dyd, ddyd), each a list of 2; :func:`paper_reference` by default.

    Attributes
    ----------
    theta, phi : list of 2 lists of N float
    w : list of 2 lists of 2 lists of N float
    ise : list of 2 float
    projections : dict
        How often each part of the projection changed something, counted per step:
        ``"theta"``, ``"phi"`` (a row scaled back onto its ball), ``"w_diagonal"``,
        ``"w_offdiagonal"`` (an entry clipped).  Evidence that the bounds bind.
    last_x : list of 4 float or None
        x of the last step (where the diagnostics evaluate G_hat).
    """

    def __init__(self, design: OracleDesign = OracleDesign(), *, reference=paper_reference):
        self.design = design
        self.reference = reference
        self.n_rules = design.mf_count ** 4
        n = self.n_rules
        self.theta = [[0.0] * n for _ in range(2)]
        self.phi = [[0.0] * n for _ in range(2)]
        self.w = [[[design.g0 if i == j else 0.0] * n for j in range(2)] for i in range(2)]
        self.ise = [0.0, 0.0]
        self.p11, self.p12, self.p22 = lyapunov_block(design.alpha1, design.alpha2, design.q_weight)
        self.r = 2.0 * design.rho ** 2
        self.projections = {"theta": 0, "phi": 0, "w_diagonal": 0, "w_offdiagonal": 0}
        self.last_x = None

    def control(self, t: float, x) -> dict:
        """The control (17) at (t, x) with the current parameters, and what it is made of."""
        d = self.design
        yd, dyd, ddyd = self.reference(t)
        e = [yd[0] - x[0], dyd[0] - x[1], yd[1] - x[2], dyd[1] - x[3]]
        # s = B^T P e: B = blockdiag([0, 1]^T) picks the second row [p12, p22] of each block
        s = [self.p12 * e[0] + self.p22 * e[1], self.p12 * e[2] + self.p22 * e[3]]
        u_r = [-s[0] / self.r, -s[1] / self.r]  # (25), R = r I
        xi = fuzzy_basis(d, x)
        f_hat = [fuzzy_output(self.theta[i], xi) for i in range(2)]
        g11 = fuzzy_output(self.w[0][0], xi)
        g12 = fuzzy_output(self.w[0][1], xi)
        g21 = fuzzy_output(self.w[1][0], xi)
        g22 = fuzzy_output(self.w[1][1], xi)
        u_fuzzy = [fuzzy_output(self.phi[i], xi) for i in range(2)]
        # bracket of (15)/(20): -f_hat + yd'' + Lambda^T e - u_r
        v = [-f_hat[i] + ddyd[i] + d.alpha2 * e[2 * i] + d.alpha1 * e[2 * i + 1] - u_r[i] for i in range(2)]
        det = g11 * g22 - g12 * g21
        u_i = [(g22 * v[0] - g12 * v[1]) / det, (g11 * v[1] - g21 * v[0]) / det]  # (15)
        g_inv_ur = [(g22 * u_r[0] - g12 * u_r[1]) / det, (g11 * u_r[1] - g21 * u_r[0]) / det]
        u_d = [u_fuzzy[0] - g_inv_ur[0], u_fuzzy[1] - g_inv_ur[1]]  # (16)
        u = [d.lam * u_d[i] + (1.0 - d.lam) * u_i[i] for i in range(2)]  # (17)
        return {"u": u, "u_direct": u_d, "u_indirect": u_i, "robust_term": u_r, "error": e,
                "sliding": s, "yd": yd, "f_hat": f_hat, "g_hat": [[g11, g12], [g21, g22]], "v": v,
                "xi": xi}

    def step(self, t: float, h: float, x) -> dict:
        """Control at (t, x), then Euler-update the parameters and ise over [t, t + h]."""
        d = self.design
        out = self.control(t, x)
        s, u_i, xi = out["sliding"], out["u_indirect"], out["xi"]
        (g11, g12), (g21, g22) = out["g_hat"]
        kpe = [g11 * s[0] + g21 * s[1], g12 * s[0] + g22 * s[1]]  # k_i^T P e = sum_j g_ji s_j
        for l in range(self.n_rules):
            # all rates at (t, x) with the parameters before the step
            for i in range(2):
                self.phi[i][l] += h * d.alpha * kpe[i] * xi[l]  # (26)
                self.theta[i][l] += h * -d.beta * s[i] * xi[l]  # (27)
                for j in range(2):
                    self.w[i][j][l] += h * -d.gamma * s[i] * u_i[j] * xi[l]  # (28)
        self._project()
        for i in range(2):
            self.ise[i] += h * out["error"][2 * i] ** 2
        self.last_x = list(x)
        return out

    def _project(self) -> None:
        """Back onto the bounded sets of (21)-(23): a row outside its ball is scaled onto the sphere."""
        d = self.design
        for name, rows, bound in (("theta", self.theta, d.theta_max), ("phi", self.phi, d.phi_max)):
            for row in rows:
                norm_sq = 0.0
                for value in row:
                    norm_sq += value * value
                if norm_sq > bound * bound:
                    scale = bound / math.sqrt(norm_sq)
                    for l in range(len(row)):
                        row[l] *= scale
                    self.projections[name] += 1
        for i in range(2):
            for j in range(2):
                low, high = (d.g_min, d.g_max) if i == j else (-d.w_offdiag_max, d.w_offdiag_max)
                key = "w_diagonal" if i == j else "w_offdiagonal"
                entries = self.w[i][j]
                clipped = False
                for l in range(len(entries)):
                    if entries[l] < low:
                        entries[l] = low
                        clipped = True
                    elif entries[l] > high:
                        entries[l] = high
                        clipped = True
                if clipped:
                    self.projections[key] += 1

    def diagnostics(self, x=None) -> dict:
        """Frobenius norms of phi, theta, w, and min_i (g_ii - |g_ij|) of G_hat at x.

        x defaults to that of the last step (the origin before any step).
        """
        def norm(rows):
            total = 0.0
            for row in rows:
                for value in row:
                    total += value * value
            return math.sqrt(total)

        if x is None:
            x = self.last_x if self.last_x is not None else [0.0] * 4
        xi = fuzzy_basis(self.design, x)
        g = [[fuzzy_output(self.w[i][j], xi) for j in range(2)] for i in range(2)]
        return {"phi_norm": norm(self.phi), "theta_norm": norm(self.theta),
                "w_norm": norm([self.w[i][j] for i in range(2) for j in range(2)]),
                "g_hat_margin": min(g[0][0] - abs(g[0][1]), g[1][1] - abs(g[1][0]))}
