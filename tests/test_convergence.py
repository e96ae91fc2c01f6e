"""The co-simulated closed loop converges to the continuous-time loop as h -> 0.

The paper's closed loop (experiments/paper.toml, rho = 0.04) is co-simulated with the
FMUs through the master at h, h/2 and h/4 (h = 0.5 ms, the paper's step; about 1 ms is
the stability limit) over 2 s, and compared with
:func:`fmu_src.closed_loop.simulate_continuous` (controller inside the ODE, DOP853 at
rtol 1e-10).  Zero-order hold of the command, the sampled controller and the explicit
Euler update of the adaptive parameters are all first order, so the error should halve
with h: observed order near 1.  BENCHMARKS.md ("Convergence") has the numbers.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from cosim.traces.generators import (case_system, case_system_data, controller_parameters_from_fmu,
                                    plant_parameters_from_fmu)
from fmu_src.closed_loop import ClosedLoopSetup, simulate_continuous

from trace_support import simulate_isolated

STOP_TIME = 2.0
SAMPLE_INTERVAL = 0.01
STEPS = (5e-4, 2.5e-4, 1.25e-4)


def _setup(system) -> ClosedLoopSetup:
    plant, x0, stepper = plant_parameters_from_fmu(system["instances"]["plant"]["parameters"])
    controller = controller_parameters_from_fmu(system["instances"]["controller"]["parameters"])
    return ClosedLoopSetup(plant=plant, controller=controller, initial_state=x0, stepper=stepper)


@pytest.mark.fmu
def test_closed_loop_converges_with_order_one(built_fmus, tmp_path):
    system = case_system("ClosedLoopRho004")
    system["experiment"].update(stop_time=STOP_TIME, output_interval=SAMPLE_INTERVAL)
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = []
        for h in STEPS:
            run_system = {**system, "experiment": {**system["experiment"], "step_size": h}}
            data = case_system_data({"system": run_system}, built_fmus,
                                    record=["plant.q1", "plant.q2", "controller.ise1", "controller.ise2"])
            runs.append(pool.submit(simulate_isolated, data, tmp_path, tag=f"h{h:g}"))
        continuous = simulate_continuous(_setup(system), stop_time=STOP_TIME,
                                         sample_interval=SAMPLE_INTERVAL, rtol=1e-10, atol=1e-12)
        results = [run.result()[0] for run in runs]
    assert continuous.completed, continuous.message

    errors = []
    for h, result in zip(STEPS, results):
        np.testing.assert_allclose(result.time, continuous.time, rtol=0, atol=1e-9)
        q = np.column_stack([result.column("plant.q1"), result.column("plant.q2")])
        errors.append(float(np.max(np.abs(q - continuous.state[:, [0, 2]]))))
    orders = [math.log2(coarse / fine) for coarse, fine in zip(errors, errors[1:])]
    # loosely first order (observed 0.999 and 0.999: a property of the scheme, not a pin) ...
    assert all(0.8 < p < 1.2 for p in orders), (errors, orders)
    # ... and small in absolute terms.  A pin: 2e-5 is the observed 7.3e-6 (at h = 0.125 ms)
    # with room for a factor 2.7, not a value derived from the scheme.
    assert errors[-1] < 2e-5, errors
    # the running integral of e^2 converges too (left rectangle rule: also first order)
    ise_errors = [float(np.max(np.abs(np.array([r.column("controller.ise1")[-1], r.column("controller.ise2")[-1]])
                                      - continuous.ise[-1]))) for r in results]
    assert ise_errors[0] > ise_errors[1] > ise_errors[2], ise_errors
