"""The monolithic closed loop: the paper's set-up and the sampling scheme."""
from __future__ import annotations


import numpy as np
import pytest

from fmu_src.closed_loop import (ClosedLoopSetup, SamplingScheme, simulate_continuous,
                                 simulate_sampled)
from fmu_src.rnfc import RNFCParameters

RHOS = (0.04, 0.08, 0.12)


@pytest.fixture(scope="module")
def paper_runs():
    """The paper's experiment: 20 s at h = 0.5 ms for each rho (Gauss-Seidel, controller first)."""
    scheme = SamplingScheme(step_size=5e-4, stop_time=20.0, record_every=4)
    return {rho: simulate_sampled(ClosedLoopSetup(controller=RNFCParameters(rho=rho)), scheme)
            for rho in RHOS}


@pytest.mark.slow
def test_paper_runs_stay_bounded(paper_runs):
    for rho, trace in paper_runs.items():
        assert trace.completed, (rho, trace.message)
        assert trace.time[-1] == pytest.approx(20.0)
        assert np.all(np.isfinite(trace.state)) and np.all(np.isfinite(trace.control))
        assert np.max(np.abs(trace.state[:, [0, 2]])) < 0.5, rho
        assert np.max(np.abs(trace.error)) < 0.25, rho


@pytest.mark.slow
def test_error_integral_falls_with_rho_on_both_joints(paper_runs):
    final_ise = np.array([paper_runs[rho].ise[-1] for rho in RHOS])  # rows: rho, columns: joint
    for joint in range(2):
        assert final_ise[0, joint] < final_ise[1, joint] < final_ise[2, joint], final_ise


@pytest.mark.slow
def test_tracking_error_small_after_transient_at_smallest_rho(paper_runs):
    trace = paper_runs[0.04]
    late = trace.time > 5.0
    assert np.max(np.abs(trace.error[late])) < 0.01


def test_ise_is_the_integral_of_the_sampled_squared_error():
    scheme = SamplingScheme(step_size=1e-3, stop_time=1.0)
    trace = simulate_sampled(ClosedLoopSetup(controller=RNFCParameters(rho=0.12)), scheme)
    # rectangle rule on the sample taken at the start of each step, as the controller integrates
    expected = np.cumsum(trace.error[1:] ** 2, axis=0) * scheme.step_size
    np.testing.assert_allclose(trace.ise[1:], expected, rtol=1e-12, atol=1e-15)


def test_jacobi_delays_the_command_by_one_step():
    setup = ClosedLoopSetup(controller=RNFCParameters(rho=0.12))
    gs = simulate_sampled(setup, SamplingScheme(step_size=1e-3, stop_time=0.05))
    jacobi = simulate_sampled(setup, SamplingScheme(step_size=1e-3, stop_time=0.05, coupling="jacobi"))
    # the first exchanged command is the same initial preview in both schemes
    np.testing.assert_array_equal(gs.state[1], jacobi.state[1])
    assert not np.allclose(gs.state[5:], jacobi.state[5:], rtol=0, atol=1e-12)


def test_multi_rate_controller_holds_its_command():
    setup = ClosedLoopSetup(controller=RNFCParameters(rho=0.12))
    trace = simulate_sampled(setup, SamplingScheme(step_size=5e-4, stop_time=0.02, controller_multiple=4))
    # the command changes only every 4 base steps (each 4-block after the first sample is constant)
    u = trace.control[1:]
    blocks = u.reshape(-1, 4, 2)
    assert np.all(blocks == blocks[:, :1, :])
    assert not np.all(blocks[1:, 0] == blocks[:-1, 0])


@pytest.mark.parametrize("field, value, fragment", [
    ("step_size", 0.0, "step_size"),
    ("stop_time", -1.0, "stop_time"),
    ("coupling", "newton", "coupling"),
    ("controller_multiple", 0, "controller_multiple"),
    ("stop_time", 0.00125, "whole number"),
])
def test_bad_scheme_is_rejected_with_the_rule(field, value, fragment):
    kwargs = dict(step_size=1e-3, stop_time=1.0)
    kwargs[field] = value
    with pytest.raises(ValueError, match=fragment):
        SamplingScheme(**kwargs)


@pytest.mark.slow
def test_sampled_loop_approaches_the_continuous_one():
    setup = ClosedLoopSetup(controller=RNFCParameters(rho=0.12))
    stop = 2.0
    cont = simulate_continuous(setup, stop_time=stop, sample_interval=1e-2)
    assert cont.completed, cont.message
    errors = []
    for h in (2e-3, 1e-3, 5e-4):
        trace = simulate_sampled(setup, SamplingScheme(step_size=h, stop_time=stop,
                                                       record_every=int(round(1e-2 / h))))
        errors.append(np.max(np.abs(trace.state - cont.state)))
    assert errors[0] > errors[1] > errors[2]
    order = np.log2(errors[0] / errors[1]), np.log2(errors[1] / errors[2])
    assert 0.6 < order[0] < 1.5 and 0.6 < order[1] < 1.5, (errors, order)
