"""Tests of fmu_src.pendulum: the corrected model of docs/model.md, "The plant" and its stepper."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fmu_src.pendulum import (
    STATE_NAMES,
    PendulumModel,
    PendulumParameters,
    PendulumStepper,
    StepperSettings,
)

# a state away from every symmetry of the model, with both velocities non-zero
GENERIC_STATE = np.array([0.3, 0.5, -0.2, 0.1])


@pytest.fixture
def model() -> PendulumModel:
    return PendulumModel(PendulumParameters())


@pytest.fixture
def free_model() -> PendulumModel:
    """No disturbance: with u = 0 the energy is conserved."""
    return PendulumModel(PendulumParameters(disturbance=False))


def random_states(count: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-1.2, -3.0, -1.2, -3.0], [1.2, 3.0, 1.2, 3.0], size=(count, 4))


# -- parameters ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"m0": 0.0}, "m0"),
        ({"m0": -1.0}, "m0"),
        ({"m1": 0.0}, "m1"),
        ({"l": -0.5}, "l"),
        ({"g": -9.81}, "g"),
        ({"m0": math.nan}, "m0"),
        ({"l": math.inf}, "l"),
        ({"g": math.nan}, "g"),
        ({"disturbance_scale": math.inf}, "disturbance_scale"),
    ],
)
def test_bad_parameters_raise_naming_the_parameter(changes, name):
    with pytest.raises(ValueError, match=rf"^{name} must"):
        PendulumParameters(**changes)


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"max_substep": 0.0}, "max_substep"),
        ({"max_substep": -1e-3}, "max_substep"),
        ({"max_substep": math.nan}, "max_substep"),
        ({"method": "euler"}, "method"),
        ({"adaptive_method": "LSODA"}, "adaptive_method"),
        ({"rtol": 0.0}, "rtol"),
        ({"atol": -1.0}, "atol"),
        ({"atol": math.inf}, "atol"),
    ],
)
def test_bad_stepper_settings_raise_naming_the_parameter(changes, name):
    with pytest.raises(ValueError, match=rf"^{name} must"):
        StepperSettings(**changes)


def test_zero_gravity_is_allowed():
    model = PendulumModel(PendulumParameters(g=0.0))
    np.testing.assert_array_equal(model.gravity([0.4, -0.3]), [0.0, 0.0])


# -- values at the origin (docs/model.md, "The plant") ------------------------------------------


def test_values_at_the_origin(model):
    origin = np.zeros(4)
    np.testing.assert_allclose(model.inertia([0.0, 0.0]), 0.125 * np.eye(2), rtol=0, atol=1e-15)
    np.testing.assert_allclose(model.input_matrix([0.0, 0.0]), np.eye(2) / 6.0, rtol=0, atol=1e-15)
    f, G = model.affine(origin)
    np.testing.assert_allclose(G, 4.0 / 3.0 * np.eye(2), rtol=0, atol=1e-14)
    np.testing.assert_allclose(f, [0.0, 0.0], rtol=0, atol=1e-15)
    p = model.params
    assert p.m1 * p.g * p.l / model.inertia([0.0, 0.0])[0, 0] == pytest.approx(19.62, rel=1e-12)


def test_linearised_gravity_gives_the_unstable_pole(model):
    # df/dq at the origin is 19.62 I: the upright pendulum has a pole at sqrt(19.62) rad/s
    eps = 1e-6
    jacobian = np.empty((2, 2))
    for k, index in enumerate((0, 2)):
        dx = np.zeros(4)
        dx[index] = eps
        jacobian[:, k] = (model.affine(dx)[0] - model.affine(-dx)[0]) / (2 * eps)
    np.testing.assert_allclose(jacobian, 19.62 * np.eye(2), rtol=1e-8, atol=1e-8)
    assert math.sqrt(jacobian[0, 0]) == pytest.approx(4.43, abs=5e-3)


def test_inertia_is_symmetric_positive_definite(model):
    for x in random_states(50):
        H = model.inertia(x[0::2])
        np.testing.assert_array_equal(H, H.T)
        assert np.all(np.linalg.eigvalsh(H) > 0.0)


# -- Lagrangian structure ---------------------------------------------------------------


def finite_difference_dH(model, q, eps=1e-6) -> np.ndarray:
    """dH[i, j, k] = dH_ij/dq_k by central differences of model.inertia."""
    dH = np.empty((2, 2, 2))
    for k in range(2):
        dq = np.zeros(2)
        dq[k] = eps
        dH[:, :, k] = (model.inertia(q + dq) - model.inertia(q - dq)) / (2 * eps)
    return dH


def test_inertia_derivative_matches_finite_differences(model):
    for x in random_states(20):
        q = x[0::2]
        np.testing.assert_allclose(
            model.inertia_derivative(q), finite_difference_dH(model, q), rtol=0, atol=1e-9
        )


def test_coriolis_is_built_from_christoffel_symbols(model):
    # the printed C (docs/model.md, "The plant") against sum_jk Gamma_ijk qd_j qd_k with Gamma
    # from finite differences of H: this fails with the scan's duplicated C2 line
    for x in random_states(30):
        q, qd = x[0::2], x[1::2]
        dH = finite_difference_dH(model, q)
        gamma = 0.5 * (dH + dH.transpose(0, 2, 1) - dH.transpose(2, 0, 1))
        expected = np.einsum("ijk,j,k->i", gamma, qd, qd)
        np.testing.assert_allclose(model.coriolis(q, qd), expected, rtol=0, atol=1e-8)


def test_coriolis_equals_coriolis_matrix_times_velocity(model):
    for x in random_states(30):
        q, qd = x[0::2], x[1::2]
        np.testing.assert_allclose(
            model.coriolis_matrix(q, qd) @ qd, model.coriolis(q, qd), rtol=0, atol=1e-14
        )


def test_dH_dt_minus_2_coriolis_matrix_is_skew_symmetric(model):
    eps = 1e-6
    for x in random_states(30):
        q, qd = x[0::2], x[1::2]
        # dH/dt along the motion, by central differences of H along qd
        dH_dt = (model.inertia(q + eps * qd) - model.inertia(q - eps * qd)) / (2 * eps)
        skew = dH_dt - 2.0 * model.coriolis_matrix(q, qd)
        assert np.abs(skew).max() > 1e-4  # not trivially zero
        np.testing.assert_allclose(skew + skew.T, np.zeros((2, 2)), rtol=0, atol=1e-9)


def test_gravity_is_the_gradient_of_the_potential(model):
    eps = 1e-6
    p = model.params

    def potential(q):
        return p.m1 * p.g * p.l * math.cos(q[0]) * math.cos(q[1])

    for x in random_states(20):
        q = x[0::2]
        grad = [
            (potential(q + eps * e) - potential(q - eps * e)) / (2 * eps) for e in np.eye(2)
        ]
        np.testing.assert_allclose(model.gravity(q), grad, rtol=0, atol=1e-9)


# -- disturbance (docs/model.md, "The paper's set-up") ---------------------------------------------------


def test_disturbance_as_printed():
    qd, t = np.array([0.7, -0.4]), 1.3
    expected = np.array(
        [
            math.sin(0.7) + 1.25 * math.sin(-0.4) + 0.25 * math.sin(1.3),
            2.5 * math.sin(0.7) + 2.0 * math.sin(-0.4) + 0.2 * math.sin(1.3),
        ]
    )
    on = PendulumModel(PendulumParameters())
    np.testing.assert_allclose(on.disturbance(qd, t), expected, rtol=1e-15)
    scaled = PendulumModel(PendulumParameters(disturbance_scale=2.5))
    np.testing.assert_allclose(scaled.disturbance(qd, t), 2.5 * expected, rtol=1e-15)
    off = PendulumModel(PendulumParameters(disturbance=False, disturbance_scale=2.5))
    np.testing.assert_array_equal(off.disturbance(qd, t), [0.0, 0.0])
    zero = PendulumModel(PendulumParameters(disturbance_scale=0.0))
    np.testing.assert_array_equal(zero.disturbance(qd, t), [0.0, 0.0])


def test_disturbance_enters_the_dynamics_through_inverse_inertia():
    on = PendulumModel(PendulumParameters())
    off = PendulumModel(PendulumParameters(disturbance=False))
    for x in random_states(10):
        t, u = 0.8, np.array([0.4, -1.1])
        difference = on.acceleration(t, x, u) - off.acceleration(t, x, u)
        expected = np.linalg.solve(on.inertia(x[0::2]), on.disturbance(x[1::2], t))
        np.testing.assert_allclose(difference, expected, rtol=1e-10, atol=1e-13)


# -- affine form and the fast path ------------------------------------------------------


def test_affine_form_reproduces_the_acceleration(model):
    rng = np.random.default_rng(7)
    for x in random_states(30):
        t, u = rng.uniform(0, 20), rng.uniform(-5, 5, 2)
        f, G = model.affine(x)
        d = model.disturbance(x[1::2], t)
        expected = f + G @ u + np.linalg.solve(model.inertia(x[0::2]), d)
        np.testing.assert_allclose(model.acceleration(t, x, u), expected, rtol=1e-12, atol=1e-12)
        xdot = model.rhs(t, x, u)
        np.testing.assert_array_equal(xdot[0::2], x[1::2])
        np.testing.assert_array_equal(xdot[1::2], model.acceleration(t, x, u))


@pytest.mark.parametrize(
    "params",
    [
        PendulumParameters(),
        PendulumParameters(disturbance=False),
        PendulumParameters(m0=2.0, m1=0.3, l=0.8, g=9.0, disturbance_scale=-1.7),
    ],
)
def test_scalar_fast_path_equals_public_rhs(params):
    model = PendulumModel(params)
    rng = np.random.default_rng(3)
    for x in random_states(50):
        t, u = rng.uniform(0, 20), rng.uniform(-5, 5, 2)
        fast = np.array(model.scalar_rhs(t, *x, *u))
        reference = model.rhs(t, x, u)
        np.testing.assert_allclose(fast, reference, rtol=1e-12, atol=1e-12)


def test_energy_at_rest_is_the_potential(model):
    p = model.params
    assert model.energy([0.0, 0.0, 0.0, 0.0]) == pytest.approx(p.m1 * p.g * p.l, rel=1e-15)
    assert model.energy([0.3, 0.0, -0.2, 0.0]) == pytest.approx(
        p.m1 * p.g * p.l * math.cos(0.3) * math.cos(-0.2), rel=1e-15
    )


# -- stepper ----------------------------------------------------------------------------


def run(stepper: PendulumStepper, u, h: float, n: int) -> np.ndarray:
    """n steps of length h from stepper.t, times computed as t0 + k h."""
    t0 = stepper.t
    for k in range(n):
        stepper.step(u, h, t=t0 + k * h)
    return stepper.x


def max_energy_drift(model, stepper, h, n) -> float:
    e0 = model.energy(stepper.x)
    drift = 0.0
    t0 = stepper.t
    for k in range(n):
        stepper.step([0.0, 0.0], h, t=t0 + k * h)
        drift = max(drift, abs(model.energy(stepper.x) - e0) / abs(e0))
    return drift


def test_energy_is_conserved_by_rk4_over_10_s(free_model):
    stepper = PendulumStepper(free_model, GENERIC_STATE, settings=StepperSettings(max_substep=1e-3))
    assert max_energy_drift(free_model, stepper, 0.01, 1000) < 1e-8
    assert stepper.t == pytest.approx(10.0, abs=1e-12)
    # the pendulum really moved: it fell over and swung through
    assert abs(stepper.x[0] - GENERIC_STATE[0]) > 1.0


def test_energy_is_conserved_by_the_adaptive_mode_over_10_s(free_model):
    settings = StepperSettings(method="adaptive", rtol=1e-12, atol=1e-12)
    stepper = PendulumStepper(free_model, GENERIC_STATE, settings=settings)
    assert max_energy_drift(free_model, stepper, 0.1, 100) < 1e-8


def test_energy_is_not_conserved_with_input_or_disturbance(free_model, model):
    # guards the conservation tests against a model in which nothing moves the energy
    driven = PendulumStepper(free_model, GENERIC_STATE)
    run(driven, [1.0, -0.5], 0.01, 50)
    disturbed = PendulumStepper(model, GENERIC_STATE)
    run(disturbed, [0.0, 0.0], 0.01, 50)
    e0 = model.energy(GENERIC_STATE)
    assert abs(free_model.energy(driven.x) - e0) > 1e-3
    assert abs(model.energy(disturbed.x) - e0) > 1e-3


def test_rk4_converges_with_order_four(model):
    x0, u = np.array([0.2, 0.0, 0.2, 0.0]), [0.3, -0.2]
    # 0.5 s: the upright pendulum is unstable, so longer horizons amplify the error
    fine = run(PendulumStepper(model, x0, settings=StepperSettings(max_substep=1e-4)), u, 0.1, 5)
    errors = []
    for substep in (0.01, 0.005, 0.0025):
        stepper = PendulumStepper(model, x0, settings=StepperSettings(max_substep=substep))
        errors.append(np.abs(run(stepper, u, 0.1, 5) - fine).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), (errors, orders)


@pytest.mark.parametrize("adaptive_method", ["DOP853", "RK45"])
def test_adaptive_agrees_with_fine_rk4(model, adaptive_method):
    x0, u = np.array([0.2, 0.0, 0.2, 0.0]), [0.3, -0.2]
    # RK4 at 1e-4 s is accurate to ~1e-12 here (see the order test)
    fine = run(PendulumStepper(model, x0, settings=StepperSettings(max_substep=1e-4)), u, 0.1, 5)
    settings = StepperSettings(method="adaptive", rtol=1e-11, atol=1e-12, adaptive_method=adaptive_method)
    adaptive = PendulumStepper(model, x0, settings=settings)
    np.testing.assert_allclose(run(adaptive, u, 0.1, 5), fine, rtol=0, atol=1e-9)
    assert adaptive.n_rhs > 0 and adaptive.n_steps > 0 and adaptive.n_calls == 5


@pytest.mark.parametrize(("h", "expected"), [(1e-3, 1), (3e-3, 3), (2.5e-3, 3), (5e-4, 1)])
def test_rk4_substep_count_is_ceil_of_h_over_max_substep(model, h, expected):
    stepper = PendulumStepper(model, GENERIC_STATE, settings=StepperSettings(max_substep=1e-3))
    stepper.step([0.0, 0.0], h)
    assert (stepper.n_steps, stepper.n_rhs, stepper.n_calls) == (expected, 4 * expected, 1)


def test_step_uses_the_given_start_time(model):
    # the disturbance depends on t, so the start time must reach the right-hand side
    a = PendulumStepper(model, GENERIC_STATE)
    b = PendulumStepper(model, GENERIC_STATE)
    a.step([0.0, 0.0], 0.01, t=0.0)
    b.step([0.0, 0.0], 0.01, t=1.0)
    assert not np.array_equal(a.x, b.x)
    assert (a.t, b.t) == (0.01, 1.01)
    # without t the step starts at stepper.t
    c = PendulumStepper(model, GENERIC_STATE, t0=1.0)
    c.step([0.0, 0.0], 0.01)
    np.testing.assert_array_equal(c.x, b.x)


def test_x_is_a_copy(model):
    stepper = PendulumStepper(model, GENERIC_STATE)
    stepper.x[0] = 99.0
    assert stepper.x[0] == GENERIC_STATE[0]


@pytest.mark.parametrize(
    ("u", "h", "t", "name"),
    [
        ([0.0, 0.0], 0.0, None, "h"),
        ([0.0, 0.0], -1e-3, None, "h"),
        ([0.0, 0.0], math.nan, None, "h"),
        ([0.0, 0.0], math.inf, None, "h"),
        ([math.nan, 0.0], 1e-3, None, "u"),
        ([0.0, math.inf], 1e-3, None, "u"),
        ([0.0, 0.0, 0.0], 1e-3, None, "u"),
        ([0.0, 0.0], 1e-3, math.nan, "t"),
    ],
)
def test_bad_step_arguments_raise_and_leave_the_state(model, u, h, t, name):
    stepper = PendulumStepper(model, GENERIC_STATE)
    before = stepper.get_state()
    with pytest.raises(ValueError, match=rf"^{name} must"):
        stepper.step(u, h, t=t)
    assert stepper.get_state() == before


@pytest.mark.parametrize("x0", [[0.0, 0.0, 0.0], [0.0, math.nan, 0.0, 0.0]])
def test_bad_initial_state_raises(model, x0):
    with pytest.raises(ValueError, match=r"^x0 must"):
        PendulumStepper(model, x0)


@pytest.mark.parametrize("method", ["rk4", "adaptive"])
def test_non_finite_result_fails_and_keeps_the_old_state(model, method):
    stepper = PendulumStepper(model, GENERIC_STATE, settings=StepperSettings(method=method))
    stepper.step([0.1, 0.1], 0.01)
    good = stepper.get_state()
    with pytest.raises(FloatingPointError):
        stepper.step([1e308, -1e308], 0.01)
    assert stepper.status == "failed" and stepper.message
    np.testing.assert_array_equal(stepper.x, good["x"])
    assert stepper.t == good["t"]
    with pytest.raises(RuntimeError, match="failed"):
        stepper.step([0.0, 0.0], 0.01)
    stepper.set_state(good)
    assert stepper.status == "running"
    stepper.step([0.0, 0.0], 0.01)


@pytest.mark.parametrize("method", ["rk4", "adaptive"])
def test_state_round_trip_is_json_safe_and_bit_identical(model, method):
    settings = StepperSettings(method=method)
    rng = np.random.default_rng(11)
    inputs = rng.uniform(-2, 2, size=(20, 2))
    original = PendulumStepper(model, GENERIC_STATE, settings=settings)
    for k in range(5):
        original.step(inputs[k], 0.01, t=k * 0.01)
    saved = json.loads(json.dumps(original.get_state()))
    restored = PendulumStepper(model, np.zeros(4), t0=123.0, settings=settings)
    restored.set_state(saved)
    assert restored.get_state() == original.get_state()
    for k in range(5, 20):
        original.step(inputs[k], 0.01, t=k * 0.01)
        restored.step(inputs[k], 0.01, t=k * 0.01)
        np.testing.assert_array_equal(restored.x, original.x)
    assert restored.get_state() == original.get_state()
    assert restored.n_calls == 20


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda s: s.pop("x"), "missing"),
        (lambda s: s.update(x=[0.0, 0.0]), r"state\['x'\]"),
        (lambda s: s.update(t=math.nan), r"state\['t'\]"),
        (lambda s: s.update(status="finished"), r"state\['status'\]"),
        (lambda s: s.update(n_rhs=-1), r"state\['n_rhs'\]"),
    ],
)
def test_set_state_rejects_bad_states(model, change, match):
    stepper = PendulumStepper(model, GENERIC_STATE)
    state = stepper.get_state()
    change(state)
    with pytest.raises(ValueError, match=match):
        stepper.set_state(state)


def test_state_names_follow_the_state_order():
    assert STATE_NAMES == ("q1", "dq1", "q2", "dq2")


def test_a_step_needing_too_many_substeps_is_refused_not_run():
    from fmu_src.pendulum import MAX_RK4_SUBSTEPS

    stepper = PendulumStepper(PendulumModel(), np.array([0.1, 0.0, 0.1, 0.0]),
                              settings=StepperSettings(max_substep=1e-3))
    with pytest.raises(ValueError, match="more than 1000000 RK4 substeps"):
        stepper.step((0.0, 0.0), 1e-3 * MAX_RK4_SUBSTEPS * 1.5)
    assert stepper.status == "running" and stepper.t == 0.0  # nothing happened
    stepper.step((0.0, 0.0), 1e-3)


@pytest.mark.parametrize("settings", [StepperSettings(), StepperSettings(max_substep=2e-4),
                                      StepperSettings(method="adaptive")])
def test_advance_on_floats_is_step(settings):
    model = PendulumModel(PendulumParameters(disturbance=True))
    a = PendulumStepper(model, [0.2, 0.1, -0.1, 0.0], settings=settings)
    b = PendulumStepper(model, [0.2, 0.1, -0.1, 0.0], settings=settings)
    # h changes between steps: the substep plan kept for one h must not leak into another
    for k, h in enumerate((5e-4, 1e-3, 5e-4, 3e-3, 5e-4)):
        u = (math.sin(k), -0.5 * k)
        state = a.advance(u[0], u[1], h, 0.01 * k)
        np.testing.assert_array_equal(b.step(np.array(u), h, t=0.01 * k), state)
        assert type(state) is tuple and all(type(v) is float for v in state)
    assert a.get_state() == b.get_state()


def test_scalar_rk4_is_the_classical_scheme_on_scalar_rhs():
    model = PendulumModel(PendulumParameters(disturbance=True))
    rhs = model.scalar_rhs
    t, dt, y, u = 0.3, 1e-3, (0.2, -0.4, 0.1, 0.3), (1.5, -2.0)
    expected = y
    for j in range(3):
        ts = t + j * dt
        k1 = rhs(ts, *expected, *u)
        k2 = rhs(ts + dt / 2, *(yi + dt / 2 * ki for yi, ki in zip(expected, k1)), *u)
        k3 = rhs(ts + dt / 2, *(yi + dt / 2 * ki for yi, ki in zip(expected, k2)), *u)
        k4 = rhs(ts + dt, *(yi + dt * ki for yi, ki in zip(expected, k3)), *u)
        expected = tuple(yi + dt / 6 * (a + 2 * (b + c) + d) for yi, a, b, c, d in zip(expected, k1, k2, k3, k4))
    np.testing.assert_allclose(model.scalar_rk4(t, dt, 3, *y, *u), expected, rtol=1e-14, atol=1e-16)


def test_undo_step_returns_to_the_state_before_the_last_step():
    stepper = PendulumStepper(PendulumModel(), [0.2, 0.0, 0.2, 0.0])
    stepper.advance(1.0, 0.0, 1e-3, 0.0)
    before = stepper.get_state()
    stepper.advance(5.0, -3.0, 1e-3)
    assert stepper.get_state() != before
    stepper.undo_step()
    assert stepper.get_state() == before
    with pytest.raises(RuntimeError, match="no step to undo"):
        stepper.undo_step()
    stepper.set_state(before)
    with pytest.raises(RuntimeError, match="no step to undo"):
        stepper.undo_step()


def test_advance_checks_like_step():
    stepper = PendulumStepper(PendulumModel(), [0.2, 0.0, 0.2, 0.0])
    with pytest.raises(ValueError, match="u must be finite"):
        stepper.advance(math.nan, 0.0, 1e-3)
    with pytest.raises(ValueError, match="h must be finite"):
        stepper.advance(0.0, 0.0, math.nan)
    with pytest.raises(ValueError, match="h must be > 0"):
        stepper.advance(0.0, 0.0, -1e-3)
    with pytest.raises(ValueError, match="t must be finite"):
        stepper.advance(0.0, 0.0, 1e-3, math.inf)
    assert stepper.n_calls == 0


def test_scalar_energy_is_energy():
    model = PendulumModel()
    rng = np.random.default_rng(5)
    for x in rng.normal(scale=0.8, size=(50, 4)):
        assert model.scalar_energy(*x) == pytest.approx(model.energy(x), rel=1e-13, abs=1e-15)
