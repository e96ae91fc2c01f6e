"""fmu_src and the FMUs against the oracle: the one independent implementation of the control law.

``tests/oracle`` is a second, deliberately plain implementation of the plant, the RNFC step
and their Gauss-Seidel closed loop, written from the equations without any code of
:mod:`fmu_src` (docs/oracle.md).  These comparisons are therefore independent checks of the
models, unlike the reference traces (regression pins made by fmu_src itself) and the
FMU-against-fmu_src comparisons (which check the FMI wrapping only):

* the building blocks agree to rounding error: basis (10), plant right-hand side, the P of
  (29), and the decoupling network (11)-(14) against the solve (15);
* the closed loops of the oracle and of fmu_src agree to 1e-10 over 2 s, for the paper's
  set-up (625 rules) and for a 3-set grid (the fast case);
* a projection-active case (narrow basis, large gains, small phi_max, theta_max,
  w_offdiag_max and a high g_min) agrees too; the test asserts that every part of the
  projection binds and that the bounds change the loop by far more than the tolerance;
* a co-simulation of that case with the built FMUs (through ``cosim.simulate``) passes the
  project's validator against the oracle's trace at 1e-10, and the oracle's trace of the same
  case without the bounds fails it.

The 1e-10 is the issue's requirement; the observed deviations are about 1e-12 (paper's loop,
on u2, whose magnitude reaches 178 N) and 5e-14 (projection case).
"""
from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

import cosim
from cosim.traces.crosscheck import Trace
from cosim.traces.validation import ToleranceMethod, compare_traces
from fmu_src.closed_loop import ClosedLoopSetup, SamplingScheme, simulate_sampled
from fmu_src.fuzzy import FuzzyBasis, GaussianGrid
from fmu_src.pendulum import PendulumModel, PendulumParameters
from fmu_src.rnfc import RNFCController, RNFCParameters, decoupled_indirect_control

import oracle
from tests.master_fixtures import paper_system

#: the issue's agreement requirement, absolute, on every recorded variable
TOLERANCE = 1e-10
STEP = 5e-4
STOP_TIME = 2.0
N_STEPS = int(round(STOP_TIME / STEP))

#: the projection-active design: test_rnfc.py's "sharp" set-up on a 3-set grid, with bounds
#: that the unbounded run exceeds by a factor 2-4 within 2 s (theta and phi rows reach about
#: 7.5, |w_ij| 0.05, w_ii down to 0.88)
BOUNDED = dict(rho=0.12, mf_count=3, mf_width=0.15, alpha=200.0, beta=200.0, gamma=1.0,
               phi_max=2.0, theta_max=2.0, w_offdiag_max=0.02, g_min=0.95)
#: the same design with the FMUs' default bounds
UNBOUNDED = dict(BOUNDED, phi_max=1000.0, theta_max=1000.0, w_offdiag_max=0.05, g_min=0.1)


def _fmu_src_loop(design: dict):
    trace = simulate_sampled(ClosedLoopSetup(controller=RNFCParameters(**design)),
                             SamplingScheme(step_size=STEP, stop_time=STOP_TIME))
    assert trace.completed, trace.message
    return trace.columns()


def _deviations(columns: dict, reference: dict) -> dict:
    np.testing.assert_array_equal(np.asarray(columns["time"]), reference["time"])
    return {name: float(np.max(np.abs(np.asarray(columns[name]) - reference[name])))
            for name in reference if name != "time"}


def _assert_agree(columns: dict, reference: dict):
    worst = _deviations(columns, reference)
    assert max(worst.values()) <= TOLERANCE, sorted(worst.items(), key=lambda item: -item[1])[:3]
    # not vacuous: the loop moved
    assert np.ptp(reference["plant.q1"]) > 0.05


# ------------------------------------------------------------------------ building blocks

def test_the_oracle_imports_only_the_standard_library():
    """No shared code with fmu_src, and no numpy/scipy whose routines fmu_src also uses."""
    allowed = {"__future__", "math", "dataclasses"}
    for path in sorted((Path(__file__).parent / "oracle").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                modules = ["." if node.level else node.module]
            else:
                continue
            for module in modules:
                assert module == "." or module.split(".")[0] in allowed, (path.name, module)


def test_the_oracles_basis_is_the_kronecker_basis():
    rng = np.random.default_rng(13)
    for count, width in ((5, 1.0), (3, 0.15)):
        design = oracle.OracleDesign(mf_count=count, mf_width=width)
        basis = FuzzyBasis(GaussianGrid.evenly_spaced(n_inputs=4, count=count, span=0.4, width=width))
        for x in rng.uniform(-0.5, 0.5, size=(5, 4)):
            np.testing.assert_allclose(oracle.fuzzy_basis(design, list(x)), basis.evaluate(x),
                                       rtol=1e-12, atol=1e-15)


def test_the_oracles_plant_is_fmu_srcs_plant():
    rng = np.random.default_rng(14)
    for scale in (0.0, 1.0):
        model = PendulumModel(PendulumParameters(disturbance_scale=scale))
        plant = oracle.OraclePlant(disturbance_scale=scale)
        for _ in range(10):
            x, u, t = rng.uniform(-1.0, 1.0, 4), rng.uniform(-5.0, 5.0, 2), rng.uniform(0.0, 20.0)
            np.testing.assert_allclose(oracle.derivative(plant, t, list(x), list(u)), model.rhs(t, x, u),
                                       rtol=1e-12, atol=1e-12)
            assert math.isclose(oracle.energy(plant, list(x)), model.energy(x), rel_tol=1e-13)


def test_the_hand_solved_lyapunov_block_is_p():
    for alpha1, alpha2, q in ((2.0, 1.0, 10.0), (3.0, 0.5, 2.0)):
        p11, p12, p22 = oracle.lyapunov_block(alpha1, alpha2, q)
        P = RNFCController(RNFCParameters(alpha1=alpha1, alpha2=alpha2, q_weight=q, mf_count=2)).P
        np.testing.assert_allclose(P[:2, :2], [[p11, p12], [p12, p22]], rtol=1e-12)
        np.testing.assert_allclose(P[2:, 2:], [[p11, p12], [p12, p22]], rtol=1e-12)
    assert oracle.lyapunov_block(2.0, 1.0, 10.0) == (15.0, 5.0, 5.0)  # docs/model.md, "The controller"


def test_the_decoupling_network_is_the_solve_where_the_couplings_are_well_conditioned():
    g, v = [[1.3, 0.4], [-0.7, 0.9]], [0.8, -1.1]
    by_network = oracle.indirect_control_by_decoupling(g[0][0], g[0][1], g[1][0], g[1][1], *v)  # (11)-(14)
    np.testing.assert_allclose(by_network, np.linalg.solve(g, v), rtol=1e-12)  # (15)
    np.testing.assert_allclose(by_network, decoupled_indirect_control(np.array(g), np.array(v)), rtol=1e-12)


# ------------------------------------------------------------------------ closed loops

def test_closed_loop_on_a_three_set_grid_agrees_with_fmu_src():
    columns, _ = oracle.simulate(design=oracle.OracleDesign(mf_count=3), step_size=STEP, n_steps=N_STEPS)
    _assert_agree(columns, _fmu_src_loop({"mf_count": 3}))


@pytest.mark.slow
def test_the_papers_closed_loop_agrees_with_fmu_src():
    """The paper's set-up, 625 rules, 2 s (about 5 s of pure Python)."""
    columns, controller = oracle.simulate(step_size=STEP, n_steps=N_STEPS)
    assert controller.n_rules == 625
    _assert_agree(columns, _fmu_src_loop({}))


@pytest.fixture(scope="module")
def bounded_oracle():
    """The oracle's run of the projection-active case: (columns, controller)."""
    return oracle.simulate(design=oracle.OracleDesign(**BOUNDED), step_size=STEP, n_steps=N_STEPS)


def test_projection_active_case_agrees_with_fmu_src(bounded_oracle):
    columns, controller = bounded_oracle
    # every part of the projection binds, in most steps
    for part, count in controller.projections.items():
        assert count > N_STEPS // 2, (part, controller.projections)
    # both rows of phi and of theta end on their spheres
    assert math.isclose(columns["controller.phi_norm"][-1], math.sqrt(2.0) * BOUNDED["phi_max"],
                        rel_tol=1e-12)
    assert math.isclose(columns["controller.theta_norm"][-1], math.sqrt(2.0) * BOUNDED["theta_max"],
                        rel_tol=1e-12)
    reference = _fmu_src_loop(BOUNDED)
    _assert_agree(columns, reference)
    # the bounds change the loop by far more than the tolerance, so dropping the projection fails
    unbounded = _fmu_src_loop(UNBOUNDED)
    assert max(_deviations(columns, unbounded)[name] for name in ("plant.q1", "plant.q2")) > 1e-3


@pytest.mark.fmu
def test_fmu_cosimulation_of_the_projection_case_validates_against_the_oracle(built_fmus, bounded_oracle):
    columns, _ = bounded_oracle
    system = paper_system(built_fmus).replace(stop_time=STOP_TIME, output_interval=STEP)
    system = system.with_parameters({f"controller.{name}": value for name, value in BOUNDED.items()})
    result = cosim.simulate(system)
    assert result.completed, result.error
    fmu_trace = Trace.from_columns(result["time"], {name: result[name] for name in result.columns})

    def oracle_trace(run):
        return Trace.from_columns(run["time"], {name: run[name] for name in oracle.COLUMNS})

    method = ToleranceMethod(rtol=0.0, atol=TOLERANCE)
    report = compare_traces(fmu_trace, oracle_trace(columns), method=method)
    assert report.alignment == "same grid"
    assert len(report.variables) == len(oracle.COLUMNS)
    assert report.passed, report.format()
    # the same check rejects the oracle's run of the case without its bounds
    unbounded, _ = oracle.simulate(design=oracle.OracleDesign(**UNBOUNDED), step_size=STEP, n_steps=N_STEPS)
    assert not compare_traces(fmu_trace, oracle_trace(unbounded), method=method).passed
