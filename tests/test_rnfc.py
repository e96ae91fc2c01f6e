"""Tests of fmu_src.rnfc: parameters, (5), (25), (29), (15)-(17), (26)-(28), projection and state."""
from __future__ import annotations

import json

import numpy as np
import pytest

from fmu_src.reference import ReferenceTrajectory, Sinusoid
from fmu_src.rnfc import (RNFCController, RNFCParameters, decoupled_indirect_control, sample_layout,
                          reference_model_matrices, solve_riccati_like, validate_rnfc_parameters)

PAPER_BLOCK = np.array([[15.0, 5.0], [5.0, 5.0]])


def _riccati_residual(P, A, B, Q, R, rho):
    M = 2.0 * np.linalg.inv(R) - np.eye(R.shape[0]) / rho ** 2
    return P @ A + A.T @ P + Q - P @ B @ M @ B.T @ P


@pytest.mark.parametrize("rho", [0.04, 0.08, 0.12])
def test_riccati_paper_setup_is_the_lyapunov_case(rho):
    A, B = reference_model_matrices(2.0, 1.0, 2)
    Q, R = 10.0 * np.eye(4), 2.0 * rho ** 2 * np.eye(2)
    solution = solve_riccati_like(A, B, Q, R, rho)
    assert solution.method == "lyapunov"
    assert solution.residual < 1e-9
    assert np.abs(_riccati_residual(solution.P, A, B, Q, R, rho)).max() < 1e-9 * 10.0
    np.testing.assert_allclose(solution.P[:2, :2], PAPER_BLOCK, rtol=1e-12)
    np.testing.assert_allclose(solution.P[2:, 2:], PAPER_BLOCK, rtol=1e-12)
    np.testing.assert_array_equal(solution.P[:2, 2:], 0.0)


@pytest.mark.parametrize("r_factor", [0.5, 0.9])
def test_riccati_care_case_for_r_below_2_rho_squared(r_factor):
    rho = 0.08
    A, B = reference_model_matrices(2.0, 1.0, 2)
    Q, R = 10.0 * np.eye(4), r_factor * 2.0 * rho ** 2 * np.eye(2)
    solution = solve_riccati_like(A, B, Q, R, rho)
    assert solution.method == "care"
    assert solution.residual < 1e-9
    scale = np.linalg.norm(solution.P @ A) + 10.0
    assert np.linalg.norm(_riccati_residual(solution.P, A, B, Q, R, rho)) < 1e-9 * scale
    np.testing.assert_array_equal(solution.P, solution.P.T)
    assert np.linalg.eigvalsh(solution.P).min() > 0.0
    # The quadratic term only adds damping: P is smaller than the Lyapunov P.
    assert solution.P[1, 1] < 5.0


def test_riccati_rejects_violation_of_33():
    A, B = reference_model_matrices(2.0, 1.0, 2)
    with pytest.raises(ValueError, match=r"\(33\)"):
        solve_riccati_like(A, B, 10.0 * np.eye(4), 2.5 * 0.04 ** 2 * np.eye(2), 0.04)
    with pytest.raises(ValueError, match=r"r_weight: condition \(33\)"):
        RNFCParameters(rho=0.04, r_weight=1.01 * 2.0 * 0.04 ** 2)


def test_reference_model_matrices_and_hurwitz_check():
    A, B = reference_model_matrices(2.0, 1.0, 2)
    np.testing.assert_array_equal(A[2:, 2:], [[0.0, 1.0], [-1.0, -2.0]])
    np.testing.assert_array_equal(B, [[0, 0], [1, 0], [0, 0], [0, 1]])
    for alpha1, alpha2 in [(0.0, 1.0), (-1.0, 1.0), (2.0, 0.0), (2.0, -3.0)]:
        with pytest.raises(ValueError, match="Hurwitz"):
            reference_model_matrices(alpha1, alpha2, 2)
        with pytest.raises(ValueError, match="alpha1, alpha2: .*Hurwitz"):
            RNFCParameters(alpha1=alpha1, alpha2=alpha2)


@pytest.mark.parametrize("changes, fragment", [
    (dict(rho=0.0), "rho: must be > 0"),
    (dict(lam=1.5), r"lam: lambda of \(17\) must lie in \[0, 1\]"),
    (dict(alpha=0.0), "alpha: must be > 0"),
    (dict(beta=-1.0), "beta: must be > 0"),
    (dict(gamma=0.0), "gamma: must be > 0"),
    (dict(q_weight=0.0), "q_weight: must be > 0"),
    (dict(r_weight=-1.0), "r_weight: must be > 0"),
    (dict(mf_count=1), "mf_count: must be >= 2"),
    (dict(mf_count=2.5), "mf_count: must be an integer"),
    (dict(mf_count="five"), "mf_count: must be an integer"),
    (dict(adaptation=2), "adaptation: must be a bool"),
    (dict(mf_width=0.0), "mf_width: must be > 0"),
    (dict(g0=0.05), r"g0: must lie in \[g_min, g_max\]"),
    (dict(g_min=0.0), "g_min: must be > 0"),
    (dict(g_max=0.05), "g_max: must be > g_min"),
    (dict(w_offdiag_max=0.1), r"w_offdiag_max: \(m - 1\) w_offdiag_max must be < g_min"),
    (dict(phi_max=0.0), "phi_max: must be > 0"),
    (dict(theta_max=float("inf")), "theta_max: must be finite"),
    (dict(rho="big"), "rho: must be a real number"),
])
def test_parameter_validation_names_the_parameter_and_the_rule(changes, fragment):
    with pytest.raises(ValueError, match=fragment):
        RNFCParameters(**changes)


def test_validation_with_more_outputs_is_stricter_for_w_offdiag_max():
    params = RNFCParameters(w_offdiag_max=0.06)
    assert validate_rnfc_parameters(params, m=2) == []
    assert any(p.startswith("w_offdiag_max") for p in validate_rnfc_parameters(params, m=3))


def test_r_value_defaults_to_2_rho_squared():
    assert RNFCParameters(rho=0.08).r_value == pytest.approx(2 * 0.08 ** 2)
    assert RNFCParameters(rho=0.08, r_weight=0.0).r_value == pytest.approx(2 * 0.08 ** 2)
    assert RNFCParameters(rho=0.08, r_weight=0.01).r_value == 0.01


@pytest.mark.parametrize("rho", [0.04, 0.08, 0.12])
def test_robust_term_25_for_the_paper_setup(rho):
    controller = RNFCController(RNFCParameters(rho=rho))
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(scale=0.3, size=4)
        yd, dyd, ddyd = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
        out = controller.control(0.0, x, reference=(yd, dyd, ddyd))
        e = np.array([yd[0] - x[0], dyd[0] - x[1], yd[1] - x[2], dyd[1] - x[3]])
        np.testing.assert_allclose(out.error, e, rtol=0, atol=1e-15)
        expected = -(5.0 / (2.0 * rho ** 2)) * (e[0::2] + e[1::2])
        np.testing.assert_allclose(out.robust_term, expected, rtol=1e-12)


def _random_controller(seed, params=RNFCParameters()):
    """A controller with random parameters inside the projection sets."""
    rng = np.random.default_rng(seed)
    controller = RNFCController(params)
    N = controller.n_rules
    controller.theta = rng.normal(scale=5.0, size=(2, N))
    controller.phi = rng.normal(scale=5.0, size=(2, N))
    w = np.empty((2, 2, N))
    w[0, 0], w[1, 1] = rng.uniform(0.5, 2.0, size=(2, N))
    w[0, 1], w[1, 0] = rng.uniform(0.01, 0.04, size=N), rng.uniform(-0.04, -0.01, size=N)
    controller.w = w
    return controller, rng


def test_control_law_15_16_17_against_a_direct_evaluation():
    params = RNFCParameters(lam=0.3)
    controller, rng = _random_controller(4, params)
    for _ in range(5):
        x = rng.normal(scale=0.3, size=4)
        t = rng.uniform(0, 10)
        out = controller.control(t, x)
        xi = controller.basis.product_form(x)
        f_hat = controller.theta @ xi
        g_hat = np.einsum("ijk,k->ij", controller.w, xi)
        yd, dyd, ddyd = ReferenceTrajectory.paper().evaluate(t)
        e = np.ravel(np.column_stack([yd - x[0::2], dyd - x[1::2]]))
        u_r = -(controller.B.T @ controller.P @ e) / params.r_value
        lam_e = 1.0 * e[0::2] + 2.0 * e[1::2]
        u_i = np.linalg.solve(g_hat, -f_hat + ddyd + lam_e - u_r)
        u_d = controller.phi @ xi - np.linalg.solve(g_hat, u_r)
        np.testing.assert_allclose(out.f_hat, f_hat, rtol=1e-11)
        np.testing.assert_allclose(out.g_hat, g_hat, rtol=1e-11)
        np.testing.assert_allclose(out.u_indirect, u_i, rtol=1e-10)
        np.testing.assert_allclose(out.u_direct, u_d, rtol=1e-10)
        np.testing.assert_allclose(out.u, 0.3 * u_d + 0.7 * u_i, rtol=1e-10)


def test_three_output_controller_runs_the_general_solve():
    reference = ReferenceTrajectory(components=(Sinusoid(0.1, 1.0, 0.0, 0.0),) * 3)
    controller = RNFCController(RNFCParameters(mf_count=2, w_offdiag_max=0.04), reference=reference)
    assert controller.n_rules == 2 ** 6
    x = np.full(6, 0.1)
    out = controller.step(0.5, 1e-3, x)
    g_hat = out.g_hat
    rhs = out.ddyd - out.f_hat + controller._lambda_map @ out.error - out.robust_term
    np.testing.assert_allclose(g_hat @ out.u_indirect, rhs, rtol=1e-12)


def test_decoupling_network_11_14_agrees_with_the_linear_solve_15():
    controller, rng = _random_controller(6)
    for _ in range(10):
        x = rng.normal(scale=0.3, size=4)
        t = rng.uniform(0, 10)
        decoupled = controller.indirect_control_decoupling(t, x)
        np.testing.assert_allclose(decoupled, controller.control(t, x).u_indirect, rtol=1e-9)


def test_decoupling_network_refuses_a_singular_coupling():
    controller = RNFCController()  # w_ij = 0 initially: C_hat = 0
    with pytest.raises(ValueError, match=r"off-diagonal part C of \(14\)"):
        controller.indirect_control_decoupling(0.0, np.zeros(4))
    with pytest.raises(ValueError, match="singular"):
        decoupled_indirect_control(np.array([[1.0, 1e-12], [0.0, 1.0]]), np.ones(2))


def test_one_euler_step_is_h_times_the_laws_26_28():
    params = RNFCParameters(alpha=2.0, beta=3.0, gamma=0.5, g_max=1e6, phi_max=1e9, theta_max=1e9)
    controller, rng = _random_controller(7, params)
    x = np.array([0.1, -0.2, 0.05, 0.3])
    h = 1e-4
    phi0, theta0, w0 = controller.phi.copy(), controller.theta.copy(), controller.w.copy()
    out = controller.step(2.0, h, x)
    xi = controller.basis.product_form(x)
    s = controller.B.T @ controller.P @ out.error
    np.testing.assert_allclose(s, out.sliding, rtol=1e-13)
    phi_rate = 2.0 * np.outer(out.g_hat.T @ s, xi)  # (26)
    theta_rate = -3.0 * np.outer(s, xi)  # (27)
    w_rate = -0.5 * s[:, None, None] * out.u_indirect[None, :, None] * xi[None, None, :]  # (28)
    assert np.abs(theta_rate).max() > 1e-3  # the step really moves the parameters
    np.testing.assert_allclose(controller.phi - phi0, h * phi_rate, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(controller.theta - theta0, h * theta_rate, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(controller.w - w0, h * w_rate, rtol=1e-9, atol=1e-15)


def test_step_returns_the_output_of_control_before_the_update():
    controller, rng = _random_controller(8)
    x = rng.normal(scale=0.2, size=4)
    preview = controller.control(1.0, x)
    out = controller.step(1.0, 1e-3, x)
    np.testing.assert_array_equal(out.u, preview.u)
    assert not np.array_equal(controller.control(1.0, x).u, preview.u)


def test_adaptation_off_freezes_parameters_but_ise_integrates():
    controller = RNFCController(RNFCParameters(adaptation=False))
    before = controller.pack_parameters()
    h = 5e-4
    expected = np.zeros(2)
    x = np.array([0.2, 0.0, 0.2, 0.0])
    for k in range(50):
        out = controller.step(k * h, h, x)
        expected += h * out.error[0::2] ** 2
    np.testing.assert_array_equal(controller.pack_parameters(), before)
    np.testing.assert_allclose(controller.ise, expected, rtol=1e-14)
    assert controller.ise.min() > 0.0

    adaptive = RNFCController()
    adaptive.step(0.0, h, x)
    assert not np.array_equal(adaptive.pack_parameters(), before)


def test_projection_keeps_g_hat_dominant_and_norms_bounded_under_huge_updates():
    params = RNFCParameters(gamma=50.0, alpha=50.0, beta=50.0, phi_max=20.0, theta_max=30.0,
                            g_min=0.2, g_max=5.0, w_offdiag_max=0.15)
    controller = RNFCController(params)
    rng = np.random.default_rng(9)
    margin_floor = params.g_min - params.w_offdiag_max
    hit_box = False
    for k in range(400):
        x = rng.normal(scale=1.5, size=4)
        reference = tuple(rng.normal(scale=20.0, size=2) for _ in range(3))
        controller.step(k * 0.01, 0.01, x, reference=reference)
        assert np.linalg.norm(controller.phi, axis=1).max() <= 20.0 * (1 + 1e-12)
        assert np.linalg.norm(controller.theta, axis=1).max() <= 30.0 * (1 + 1e-12)
        hit_box = hit_box or np.isclose(np.abs(controller.w[0, 1]).max(), 0.15)
    assert hit_box, "the updates never reached the box: the test would prove nothing"
    assert np.linalg.norm(controller.theta, axis=1).max() == pytest.approx(30.0)
    for _ in range(200):
        x = rng.normal(scale=3.0, size=4)
        margin = controller.g_hat_margin(x)
        assert margin >= margin_floor - 1e-12
        g_hat = controller.control(0.0, x).g_hat
        assert abs(np.linalg.det(g_hat)) > 0.0
    assert controller.diagnostics()["g_hat_margin"] >= margin_floor - 1e-12


def test_state_round_trip_gives_bit_identical_continuation():
    controller = RNFCController(RNFCParameters(rho=0.08))
    rng = np.random.default_rng(10)
    xs = rng.normal(scale=0.3, size=(40, 4))
    for k in range(20):
        controller.step(k * 1e-3, 1e-3, xs[k])
    state = json.loads(json.dumps(controller.get_state()))
    twin = RNFCController(RNFCParameters(rho=0.08))
    twin.set_state(state)
    for k in range(20, 40):
        a = controller.step(k * 1e-3, 1e-3, xs[k])
        b = twin.step(k * 1e-3, 1e-3, xs[k])
        np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(controller.pack_parameters(), twin.pack_parameters())
    np.testing.assert_array_equal(controller.ise, twin.ise)
    assert controller.diagnostics() == twin.diagnostics()
    with pytest.raises(ValueError, match="n_rules"):
        RNFCController(RNFCParameters(mf_count=3)).set_state(state)


def test_step_rejects_bad_inputs_and_keeps_state():
    controller = RNFCController()
    before = controller.get_state()
    with pytest.raises(ValueError, match="h: step length"):
        controller.step(0.0, 0.0, np.zeros(4))
    with pytest.raises(ValueError, match="x: must be finite"):
        controller.step(0.0, 1e-3, np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="x: expected shape"):
        controller.step(0.0, 1e-3, np.zeros(3))
    assert controller.get_state() == before


def test_rule_table_initialises_consequents():
    controller = RNFCController()
    controller.apply_rules("theta", 0, ["IF q1 is PB THEN 2.5", "IF q1 is PB and dq2 is NB THEN -1"])
    controller.apply_rules("w", (1, 1), ["IF x3 is ZE THEN 2.0"], default=1.0)
    x = np.array([0.4, 0.0, 0.0, -0.4])
    out = controller.control(0.0, x)
    table = controller.rule_table(["IF q1 is PB THEN 2.5", "IF q1 is PB and dq2 is NB THEN -1"])
    assert out.f_hat[0] == pytest.approx(table.output(x), rel=1e-12)
    assert 0.0 < out.f_hat[0] < 2.5
    with pytest.raises(ValueError, match="consequents of w"):
        controller.apply_rules("w", (0, 1), ["IF q1 is NB THEN 1.0"])
    with pytest.raises(ValueError, match="target"):
        controller.apply_rules("psi", 0, [])


def test_parameter_rates_match_the_euler_step_inside_the_sets():
    controller, rng = _random_controller(11, RNFCParameters(g_max=1e6, phi_max=1e9, theta_max=1e9))
    x = rng.normal(scale=0.3, size=4)
    out = controller.control(1.0, x)
    rates = controller.parameter_rates(out, x)
    before = controller.pack_parameters()
    controller.step(1.0, 1e-6, x)
    np.testing.assert_allclose((controller.pack_parameters() - before) / 1e-6, rates, rtol=1e-6, atol=1e-9)


def test_diagnostics_report_the_norms_and_the_margin_at_the_last_stepped_x():
    controller, rng = _random_controller(12)
    assert controller.diagnostics()["g_hat_margin"] == pytest.approx(controller.g_hat_margin(np.zeros(4)))
    x = rng.normal(scale=0.3, size=4)
    controller.step(0.0, 1e-3, x)
    controller.control(0.0, rng.normal(size=4))  # a preview must not move the diagnostics' x
    diagnostics = controller.diagnostics()
    assert diagnostics["phi_norm"] == pytest.approx(np.linalg.norm(controller.phi), rel=1e-12)
    assert diagnostics["theta_norm"] == pytest.approx(np.linalg.norm(controller.theta), rel=1e-12)
    assert diagnostics["w_norm"] == pytest.approx(np.linalg.norm(controller.w), rel=1e-12)
    g_hat = np.einsum("ijk,k->ij", controller.w, controller.basis.product_form(x))
    expected = min(g_hat[0, 0] - abs(g_hat[0, 1]), g_hat[1, 1] - abs(g_hat[1, 0]))
    assert diagnostics["g_hat_margin"] == pytest.approx(expected, rel=1e-12)
    other = rng.normal(size=4)
    assert controller.diagnostics(x=other)["g_hat_margin"] == pytest.approx(controller.g_hat_margin(other))


def test_assigning_w_outside_the_projection_box_is_refused():
    controller = RNFCController()
    w = controller.w.copy()
    w[0, 1, 7] = 0.06
    with pytest.raises(ValueError, match="w: w_ii must lie in"):
        controller.w = w
    w[0, 1, 7] = 0.0
    w[1, 1, 3] = 0.05
    with pytest.raises(ValueError, match="w: w_ii must lie in"):
        controller.w = w


def test_a_rule_grid_beyond_the_limit_is_refused():
    from fmu_src.rnfc import MAX_RULES

    assert 31 ** 4 <= MAX_RULES < 32 ** 4
    with pytest.raises(ValueError, match=r"mf_count: mf_count\^\(2m\) = 1048576 rules exceeds"):
        RNFCParameters(mf_count=32)


class _OneLawFlipped(RNFCController):
    """The controller with the sign of one adaptive law (26), (27) or (28) reversed."""

    rows = {"theta (27)": slice(0, 2), "phi (26)": slice(2, 4), "w (28)": slice(4, 8)}

    def __init__(self, params, *, law):
        super().__init__(params)
        self._flipped = self.rows[law]

    def _rate_coefficients(self, sliding, g_flat, u_indirect):
        coefficients = super()._rate_coefficients(sliding, g_flat, u_indirect)
        coefficients[self._flipped] = [-value for value in coefficients[self._flipped]]
        return coefficients


def _closed_loop_ise(controller, *, stop_time=10.0, h=1e-3):
    from fmu_src.pendulum import PendulumModel, PendulumStepper

    plant = PendulumStepper(PendulumModel(), np.array([0.2, 0.0, 0.2, 0.0]))
    for k in range(int(round(stop_time / h))):
        out = controller.step(k * h, h, plant.x)
        plant.step(out.u, h, t=k * h)
    return float(controller.ise.sum())


@pytest.mark.slow
def test_each_adaptive_law_has_the_sign_that_lowers_the_tracking_error():
    """With the paper's gains the robust term hides the laws (a badly conditioned basis,
    docs/model.md, "The paper's set-up"); a narrow basis and large gains make each law's sign visible in
    closed loop, by performance rather than by retyping the formulas.

    The factors 0.97 and 0.99 are pins taken from observed output, not bounds derived from
    the theory.  Observed ise ratios: adapted / frozen 0.936; adapted / flipped 0.951
    (theta, 27), 0.958 (phi, 26) and 0.975 (w, 28), so the w law has about 1.5 % headroom.
    tests/test_oracle.py checks the laws themselves against an independent implementation.
    """
    sharp = dict(rho=0.12, mf_width=0.15, alpha=200.0, beta=200.0, gamma=1.0)
    adapted = _closed_loop_ise(RNFCController(RNFCParameters(**sharp)))
    frozen = _closed_loop_ise(RNFCController(RNFCParameters(**sharp, adaptation=False)))
    assert adapted < 0.97 * frozen, (adapted, frozen)  # pin: observed 0.936
    for law in _OneLawFlipped.rows:
        flipped = _closed_loop_ise(_OneLawFlipped(RNFCParameters(**sharp), law=law))
        assert adapted < 0.99 * flipped, (law, adapted, flipped)  # pin: observed 0.951-0.975


def test_finite_inputs_whose_sum_overflows_are_not_called_non_finite():
    controller = RNFCController()
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.raises(FloatingPointError, match="non-finite control"):
            controller.step(0.0, 1e-3, np.array([1.7e308, 1.7e308, 0.0, 0.0]))
    with pytest.raises(ValueError, match="x: must be finite"):
        controller.step(0.0, 1e-3, np.array([np.nan, 0.0, 0.0, 0.0]))


def test_advance_returns_the_values_of_step_as_floats():
    a, rng = _random_controller(13)
    b, _ = _random_controller(13)
    layout = sample_layout(2)
    for k in range(5):
        x = rng.normal(scale=0.3, size=4)
        preview = a.control_sample(k * 1e-3, list(x))
        np.testing.assert_array_equal(np.array(preview[layout["u"]]), b.control(k * 1e-3, x).u)
        sample = a.advance(k * 1e-3, 1e-3, list(x))
        out = b.step(k * 1e-3, 1e-3, x)
        assert sample == preview and all(type(value) is float for value in sample)
        for name, part in layout.items():
            np.testing.assert_array_equal(np.array(sample[part]), getattr(out, name).ravel(), err_msg=name)
    np.testing.assert_array_equal(a.pack_parameters(), b.pack_parameters())
    assert a.ise_values == tuple(b.ise) and a.ise_values[0] > 0.0


class _AlwaysProjected(RNFCController):
    """Projects exactly after every step, as the controller did before the bookkeeping."""

    def advance(self, t, h, x, *, reference=None):
        self._invalidate_projection()
        return super().advance(t, h, x, reference=reference)


class _CountingProjections(RNFCController):
    exact = 0

    def _project_box(self):
        self.exact += 1
        super()._project_box()


@pytest.mark.parametrize("setting", ["huge updates", "paper"])
def test_skipped_projections_are_exactly_those_that_would_change_nothing(setting):
    if setting == "huge updates":  # the sets' bounds are hit often (see the test above)
        params = RNFCParameters(gamma=50.0, alpha=50.0, beta=50.0, phi_max=20.0, theta_max=30.0,
                                g_min=0.2, g_max=5.0, w_offdiag_max=0.15)
        scale, h, steps = 1.5, 0.01, 300
    else:  # near the paper's targets, with the internal reference
        params, scale, h, steps = RNFCParameters(), 0.05, 5e-4, 300
    skipping, always = _CountingProjections(params), _AlwaysProjected(params)
    rng = np.random.default_rng(14)
    for k in range(steps):
        x = rng.normal(scale=scale, size=4)
        reference = tuple(rng.normal(scale=20.0 * scale, size=2) for _ in range(3)) if setting != "paper" else None
        a = skipping.advance(k * h, h, x, reference=reference)
        b = always.advance(k * h, h, x, reference=reference)
        assert a == b
    np.testing.assert_array_equal(skipping.pack_parameters(), always.pack_parameters())
    if setting == "paper":
        assert skipping.exact < steps / 10  # the bookkeeping really skipped projections
    else:
        assert np.abs(skipping.w[0, 1]).max() == pytest.approx(0.15)  # and the box was reached


def test_parameter_views_are_read_only_and_setters_are_projected_at_the_next_step():
    controller = RNFCController(RNFCParameters(theta_max=1.0))
    with pytest.raises(ValueError, match="read-only"):
        controller.theta[0, 0] = 5.0
    controller.step(0.0, 1e-3, np.zeros(4))  # the bookkeeping now knows the sets' slack
    theta = np.zeros((2, controller.n_rules))
    theta[0, 0] = 5.0  # outside the ball of (22)
    controller.theta = theta
    controller.step(1e-3, 1e-3, np.zeros(4))
    assert np.linalg.norm(controller.theta[0]) <= 1.0 * (1 + 1e-12)
    vector = controller.pack_parameters()
    layout = controller.layout
    vector[layout.phi] = 100.0  # rows of norm 2500, outside the balls of (21)
    w = vector[layout.w].reshape(2, 2, -1)
    w[0, 0], w[0, 1] = 150.0, 0.06  # beyond g_max and w_offdiag_max, G_hat still invertible
    vector[layout.w] = w.ravel()
    controller.unpack_parameters(vector)
    controller.step(2e-3, 1e-3, np.zeros(4))
    assert controller.w[0, 0].max() == controller.params.g_max and controller.w[0, 1].max() == 0.05
    assert np.linalg.norm(controller.phi, axis=1).max() <= 1000.0 * (1 + 1e-12)


def test_set_state_refuses_a_malformed_last_x():
    controller = RNFCController()
    controller.step(0.0, 1e-3, np.zeros(4))
    state = controller.get_state()
    state["last_x"] = [0.0, float("nan"), 0.0, 0.0]
    with pytest.raises(ValueError, match="last_x"):
        RNFCController().set_state(state)
