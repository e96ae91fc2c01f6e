"""The oracle's pendulum: the equations of section 6 as printed in the model document (docs/model.md), and RK4.

Everything is scalar Python arithmetic on the formulas themselves; nothing is shared
with :mod:`fmu_src.pendulum` (not even the grouping of the terms).  With c_i = cos q_i,
s_i = sin q_i, a = m1^2 l^2 / (m0 + m1) and b = m1 l^2::

    H11 = b (1/3 + c2^2 + s1^2 s2^2) - a (c1^2 c2^2 + s1^2 s2^2)
    H12 = H21 = (2a - b) c1 s1 c2 s2
    H22 = b (1/3 + s2^2 + c1^2 c2^2) - a (s1^2 s2^2 + c1^2 c2^2)
    C1  = a (qd1^2 + qd2^2) c1 s1 (c2^2 - s2^2) + 2a qd1 qd2 (c1^2 - s1^2) c2 s2
          + b (qd1^2 + qd2^2) c1 s1 s2^2 - 2b qd1 qd2 c1^2 c2 s2
    C2  = a (qd1^2 + qd2^2) (c1^2 - s1^2) c2 s2 + 2a qd1 qd2 c1 s1 (c2^2 - s2^2)
          + b (qd1^2 + qd2^2) s1^2 c2 s2 - 2b qd1 qd2 c1 s1 c2^2
    Z   = -m1 g l [s1 c2, c1 s2]
    N   = m1 l / (m0 + m1) [[c1 c2, -s1 s2], [-s1 s2, c1 c2]]
    d1  = sin qd1 + 1.25 sin qd2 + 0.25 sin t
    d2  = 2.5 sin qd1 + 2 sin qd2 + 0.2 sin t

    H qdd + C + Z = N u + d
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class OraclePlant:
    """Plant constants as plain numbers (SI units), the paper's values by default.

    Parameters
    ----------
    m0, m1 : float
        Carriage and pendulum masses [kg].
    l : float
        Half-length of the pendulum [m].
    g : float
        Gravitational acceleration [m/s^2].
    disturbance_scale : float
        Factor on d(qd, t); 0 switches the disturbance off.
    max_substep : float
        Largest RK4 substep [s]; a communication step h takes ceil(h / max_substep) substeps.
    """

    m0: float = 1.0
    m1: float = 0.5
    l: float = 0.5
    g: float = 9.81
    disturbance_scale: float = 1.0
    max_substep: float = 1e-3


def acceleration(plant: OraclePlant, t: float, x, u) -> tuple[float, float]:
    """qdd = H^-1 (N u + d - C - Z), the 2x2 system solved by Cramer's rule.

    Parameters
    ----------
    plant : OraclePlant
    t : float
        Time [s].
    x : sequence of 4 float
        [q1, dq1, q2, dq2] [rad, rad/s].
    u : sequence of 2 float
        Forces [N].

    Returns
    -------
    (ddq1, ddq2) : tuple of float
        [rad/s^2].
    """
    q1, qd1, q2, qd2 = x
    u1, u2 = u
    m0, m1, l, g = plant.m0, plant.m1, plant.l, plant.g
    a = m1 ** 2 * l ** 2 / (m0 + m1)
    b = m1 * l ** 2
    c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)

    h11 = b * (1.0 / 3.0 + c2 ** 2 + s1 ** 2 * s2 ** 2) - a * (c1 ** 2 * c2 ** 2 + s1 ** 2 * s2 ** 2)
    h12 = (2.0 * a - b) * c1 * s1 * c2 * s2
    h21 = h12
    h22 = b * (1.0 / 3.0 + s2 ** 2 + c1 ** 2 * c2 ** 2) - a * (s1 ** 2 * s2 ** 2 + c1 ** 2 * c2 ** 2)

    cc1 = (a * (qd1 ** 2 + qd2 ** 2) * c1 * s1 * (c2 ** 2 - s2 ** 2)
           + 2.0 * a * qd1 * qd2 * (c1 ** 2 - s1 ** 2) * c2 * s2
           + b * (qd1 ** 2 + qd2 ** 2) * c1 * s1 * s2 ** 2
           - 2.0 * b * qd1 * qd2 * c1 ** 2 * c2 * s2)
    cc2 = (a * (qd1 ** 2 + qd2 ** 2) * (c1 ** 2 - s1 ** 2) * c2 * s2
           + 2.0 * a * qd1 * qd2 * c1 * s1 * (c2 ** 2 - s2 ** 2)
           + b * (qd1 ** 2 + qd2 ** 2) * s1 ** 2 * c2 * s2
           - 2.0 * b * qd1 * qd2 * c1 * s1 * c2 ** 2)

    z1 = -m1 * g * l * s1 * c2
    z2 = -m1 * g * l * c1 * s2

    gain = m1 * l / (m0 + m1)
    n11, n12 = gain * c1 * c2, -gain * s1 * s2
    n21, n22 = -gain * s1 * s2, gain * c1 * c2

    scale = plant.disturbance_scale
    d1 = scale * (math.sin(qd1) + 1.25 * math.sin(qd2) + 0.25 * math.sin(t))
    d2 = scale * (2.5 * math.sin(qd1) + 2.0 * math.sin(qd2) + 0.2 * math.sin(t))

    r1 = n11 * u1 + n12 * u2 + d1 - cc1 - z1
    r2 = n21 * u1 + n22 * u2 + d2 - cc2 - z2
    det = h11 * h22 - h12 * h21
    return (r1 * h22 - h12 * r2) / det, (h11 * r2 - h21 * r1) / det


def derivative(plant: OraclePlant, t: float, x, u) -> list[float]:
    """xdot = [dq1, ddq1, dq2, ddq2] for the state x = [q1, dq1, q2, dq2]."""
    ddq1, ddq2 = acceleration(plant, t, x, u)
    return [x[1], ddq1, x[3], ddq2]


def energy(plant: OraclePlant, x) -> float:
    """E = qd^T H qd / 2 + m1 g l c1 c2 [J]."""
    q1, qd1, q2, qd2 = x
    m0, m1, l, g = plant.m0, plant.m1, plant.l, plant.g
    a = m1 ** 2 * l ** 2 / (m0 + m1)
    b = m1 * l ** 2
    c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)
    h11 = b * (1.0 / 3.0 + c2 ** 2 + s1 ** 2 * s2 ** 2) - a * (c1 ** 2 * c2 ** 2 + s1 ** 2 * s2 ** 2)
    h12 = (2.0 * a - b) * c1 * s1 * c2 * s2
    h22 = b * (1.0 / 3.0 + s2 ** 2 + c1 ** 2 * c2 ** 2) - a * (s1 ** 2 * s2 ** 2 + c1 ** 2 * c2 ** 2)
    kinetic = 0.5 * (h11 * qd1 * qd1 + 2.0 * h12 * qd1 * qd2 + h22 * qd2 * qd2)
    return kinetic + m1 * g * l * c1 * c2


def rk4_step(plant: OraclePlant, t: float, h: float, x, u) -> list[float]:
    """Advance x over [t, t + h] with u held, by classical RK4 in ceil(h / max_substep) equal substeps.

    Parameters
    ----------
    plant : OraclePlant
    t, h : float
        Start and length of the communication step [s].
    x : sequence of 4 float
        State at t.
    u : sequence of 2 float
        Forces held over the step [N].

    Returns
    -------
    list of 4 float
        State at t + h.
    """
    # the 1e-9 keeps h = 2 max_substep at 2 substeps despite rounding of the ratio
    substeps = max(1, math.ceil(h / plant.max_substep - 1e-9))
    dt = h / substeps
    y = [float(v) for v in x]
    for j in range(substeps):
        ts = t + j * dt
        k1 = derivative(plant, ts, y, u)
        y2 = [y[i] + 0.5 * dt * k1[i] for i in range(4)]
        k2 = derivative(plant, ts + 0.5 * dt, y2, u)
        y3 = [y[i] + 0.5 * dt * k2[i] for i in range(4)]
        k3 = derivative(plant, ts + 0.5 * dt, y3, u)
        y4 = [y[i] + dt * k3[i] for i in range(4)]
        k4 = derivative(plant, ts + dt, y4, u)
        y = [y[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(4)]
    return y
