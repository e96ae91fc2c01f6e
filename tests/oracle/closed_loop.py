"""The oracle's closed loop: Gauss-Seidel sample-and-hold, controller first, then plant.

At the communication points t_k = t0 + k h (k = 0, 1, ...)::

    u_k     = control(t_k, x_k)          the controller samples the plant's state, then adapts
    x_{k+1} = RK4 over [t_k, t_{k+1}] with u_k held

A sample is recorded at t0 (the plant's initial state and the controller's preview
control(t0, x0) with ise = 0) and after every ``record_every`` steps, labelled with the
time after the step: x_{k+1} beside the controller's outputs of step k (u_k, e(t_k), u_r(t_k),
ise and the diagnostics after the update).  That is what a co-simulation master records
after each step of the paper's experiment.
"""
from __future__ import annotations

from .controller import OracleController, OracleDesign
from .plant import OraclePlant, energy, rk4_step

#: the paper's initial state [q1, dq1, q2, dq2] (section 6)
PAPER_INITIAL_STATE = (0.2, 0.0, 0.2, 0.0)

#: recorded columns, named like the co-simulation's ``instance.variable``
COLUMNS = ("plant.q1", "plant.dq1", "plant.q2", "plant.dq2", "plant.energy",
           "controller.u1", "controller.u2", "controller.qd1", "controller.qd2",
           "controller.e1", "controller.e2", "controller.ise1", "controller.ise2",
           "controller.ur1", "controller.ur2", "controller.phi_norm", "controller.theta_norm",
           "controller.w_norm", "controller.g_hat_margin")


def _sample(plant, x, out, ise, diagnostics) -> list[float]:
    return [x[0], x[1], x[2], x[3], energy(plant, x),
            out["u"][0], out["u"][1], out["yd"][0], out["yd"][1],
            out["error"][0], out["error"][2], ise[0], ise[1],
            out["robust_term"][0], out["robust_term"][1],
            diagnostics["phi_norm"], diagnostics["theta_norm"], diagnostics["w_norm"],
            diagnostics["g_hat_margin"]]


def simulate(*, plant: OraclePlant = OraclePlant(), design: OracleDesign = OracleDesign(),
             x0=PAPER_INITIAL_STATE, step_size: float = 5e-4, n_steps: int = 4000,
             record_every: int = 1, start_time: float = 0.0) -> tuple[dict, OracleController]:
    """Run the closed loop for ``n_steps`` steps of ``step_size``.

    Returns
    -------
    columns : dict
        ``"time"`` and every name of :data:`COLUMNS` -> list of float, one per sample.
    controller : OracleController
        The controller after the run (its ``projections`` counters say whether bounds bound).
    """
    controller = OracleController(design)
    x = [float(v) for v in x0]
    preview = controller.control(start_time, x)
    times = [start_time]
    rows = [_sample(plant, x, preview, [0.0, 0.0], controller.diagnostics(x=x))]
    for k in range(n_steps):
        t = start_time + k * step_size
        out = controller.step(t, step_size, x)
        x = rk4_step(plant, t, step_size, x, out["u"])
        if (k + 1) % record_every == 0:
            times.append(start_time + (k + 1) * step_size)
            rows.append(_sample(plant, x, out, controller.ise, controller.diagnostics()))
    columns = {"time": times}
    for j, name in enumerate(COLUMNS):
        columns[name] = [row[j] for row in rows]
    return columns, controller
