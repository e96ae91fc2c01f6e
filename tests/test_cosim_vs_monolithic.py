"""The co-simulation of our two FMUs against the monolithic sampled simulation of fmu_src.

A consistency check of the master and the FMI wrapping, not of the models: the exchange is
implemented twice, independently (cosim's master with fmpy and the FMUs;
fmu_src.closed_loop in process), but both run the same fmu_src plant and controller, so a
wrong model equation would pass.  tests/test_oracle.py is the independent check of the
models.  They must agree to rounding error: at most 1e-9 on every state and controller
output (observed: 0).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import cosim
from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_sampled
from fmu_src.rnfc import RNFCParameters
from tests.master_fixtures import paper_system

pytestmark = pytest.mark.fmu

TOLERANCE = 1e-9


def _with_multiples(system, *, controller: int, plant: int = 1):
    instances = tuple(dataclasses.replace(spec, step_multiple={"controller": controller,
                                                                "plant": plant}[spec.name])
                      for spec in system.instances)
    return dataclasses.replace(system, instances=instances)


def _held(reference, *, instance: str, multiple: int):
    """`reference` as the master records an instance that steps every `multiple` base steps.

    Between its communication points the master shows the values the instance reported at
    the last one (docs/running.md, multi-rate recording); the sampled simulation records every
    instance after each base step, which for a slow one is its value at the end of the macro
    step still running.  At the communication points (and at the end) the two agree.
    """
    rows = np.arange(len(reference["time"]))
    held = multiple * (rows // multiple)
    held[-1] = rows[-1]
    return {name: values[held] if name.startswith(f"{instance}.") else values
            for name, values in reference.items()}


def _compare(result, trace, *, controller_multiple: int = 1):
    reference = _held(trace.columns(), instance="controller", multiple=controller_multiple)
    assert result.completed, result.error
    np.testing.assert_allclose(result["time"], reference["time"], rtol=0, atol=1e-12)
    worst = {}
    for name, expected in reference.items():
        if name == "time":
            continue
        deviation = np.max(np.abs(result[name] - expected))
        worst[name] = deviation
        assert deviation <= TOLERANCE, (name, deviation)
    return worst


@pytest.mark.parametrize("algorithm, rho, controller_multiple, stop_time", [
    ("gauss-seidel", 0.04, 1, 2.0),   # the paper's loop
    ("jacobi", 0.12, 1, 1.0),         # Jacobi's one-step delay is unstable at rho = 0.04 (docs/model.md)
    ("gauss-seidel", 0.12, 4, 1.0),   # multi-rate: the controller samples every 4 plant steps
    ("jacobi", 0.12, 4, 1.0),
])
def test_cosimulation_matches_monolithic_reference(built_fmus, algorithm, rho, controller_multiple,
                                                   stop_time):
    h = 5e-4
    system = paper_system(built_fmus).replace(stop_time=stop_time, algorithm=algorithm,
                                              output_interval=h)
    system = _with_multiples(system.with_parameters({"controller.rho": rho}),
                             controller=controller_multiple)
    result = cosim.simulate(system)

    trace = simulate_sampled(
        ClosedLoopSetup(controller=RNFCParameters(rho=rho)),
        SamplingScheme(step_size=h, stop_time=stop_time, coupling=algorithm,
                       controller_multiple=controller_multiple))
    assert trace.completed, trace.message
    worst = _compare(result, trace, controller_multiple=controller_multiple)
    # the comparison is not vacuous: the loop moved, and the schemes differ from each other
    assert np.ptp(result["plant.q1"]) > 0.05
    assert max(worst.values()) <= TOLERANCE


def test_the_comparison_can_fail(built_fmus):
    """A 1 % change of m1 in the FMU must break the 1e-9 agreement."""
    system = paper_system(built_fmus).replace(stop_time=0.5, output_interval=5e-4)
    result = cosim.simulate(system.with_parameters({"plant.m1": 0.505}))
    trace = simulate_sampled(ClosedLoopSetup(), SamplingScheme(step_size=5e-4, stop_time=0.5))
    with pytest.raises(AssertionError):
        _compare(result, trace)
