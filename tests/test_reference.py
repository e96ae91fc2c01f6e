"""Tests of fmu_src.reference: targets and their analytic derivatives."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.reference import ReferenceTrajectory, Sinusoid

CONFIGURED = ReferenceTrajectory(
    (
        Sinusoid(amplitude=0.3, frequency=2.5, phase=0.7, offset=-0.1),
        Sinusoid(amplitude=-0.2, frequency=0.4, phase=-1.1, offset=0.25),
        Sinusoid(amplitude=0.05, frequency=7.0, phase=0.0, offset=0.0),
    )
)


@pytest.mark.parametrize("t", [0.0, 0.4, 1.0, math.pi / 2, 7.3, 20.0])
def test_paper_targets(t):
    yd, dyd, ddyd = ReferenceTrajectory.paper().evaluate(t)
    # qd1 = (pi/15) sin t, qd2 = (pi/15) cos t + (pi/30) cos t as printed
    np.testing.assert_allclose(
        yd, [math.pi / 15 * math.sin(t), (math.pi / 15 + math.pi / 30) * math.cos(t)],
        rtol=1e-14, atol=1e-15,
    )
    np.testing.assert_allclose(
        dyd, [math.pi / 15 * math.cos(t), -math.pi / 10 * math.sin(t)], rtol=1e-14, atol=1e-15
    )
    np.testing.assert_allclose(
        ddyd, [-math.pi / 15 * math.sin(t), -math.pi / 10 * math.cos(t)], rtol=1e-14, atol=1e-15
    )


def test_paper_components():
    reference = ReferenceTrajectory.paper()
    assert reference.m == 2
    assert reference.components[0] == Sinusoid(math.pi / 15, 1.0, 0.0, 0.0)
    assert reference.components[1] == Sinusoid(math.pi / 10, 1.0, math.pi / 2, 0.0)


@pytest.mark.parametrize("t", [0.0, 0.9, 3.3, 12.0])
def test_derivatives_match_finite_differences(t):
    eps = 1e-5
    yd, dyd, ddyd = CONFIGURED.evaluate(t)
    plus, minus = CONFIGURED.evaluate(t + eps), CONFIGURED.evaluate(t - eps)
    np.testing.assert_allclose(dyd, (plus[0] - minus[0]) / (2 * eps), rtol=0, atol=1e-8)
    np.testing.assert_allclose(ddyd, (plus[1] - minus[1]) / (2 * eps), rtol=0, atol=1e-7)
    np.testing.assert_allclose(
        ddyd, (plus[0] - 2 * yd + minus[0]) / eps**2, rtol=0, atol=1e-4
    )


def test_components_are_configurable():
    yd, dyd, ddyd = CONFIGURED.evaluate(0.0)
    assert CONFIGURED.m == 3
    assert yd.shape == dyd.shape == ddyd.shape == (3,)
    np.testing.assert_allclose(
        yd, [-0.1 + 0.3 * math.sin(0.7), 0.25 - 0.2 * math.sin(-1.1), 0.0], rtol=1e-15
    )
    np.testing.assert_allclose(
        dyd, [0.3 * 2.5 * math.cos(0.7), -0.2 * 0.4 * math.cos(-1.1), 0.05 * 7.0], rtol=1e-15
    )
    for component, value in zip(CONFIGURED.components, yd):
        assert component.evaluate(0.0)[0] == pytest.approx(value, rel=1e-15)


def test_a_list_of_components_is_stored_as_a_tuple():
    reference = ReferenceTrajectory([Sinusoid(0.1, 1.0)])
    assert isinstance(reference.components, tuple)
    assert hash(reference) == hash(ReferenceTrajectory((Sinusoid(0.1, 1.0),)))


def test_constant_set_points_have_zero_derivatives():
    yd, dyd, ddyd = ReferenceTrajectory.constant([0.1, -0.2]).evaluate(4.2)
    np.testing.assert_array_equal(yd, [0.1, -0.2])
    np.testing.assert_array_equal(np.abs(dyd), [0.0, 0.0])
    np.testing.assert_array_equal(np.abs(ddyd), [0.0, 0.0])


def test_evaluate_returns_fresh_arrays():
    reference = ReferenceTrajectory.paper()
    first = reference.evaluate(1.0)
    first[0][:] = 99.0
    np.testing.assert_array_less(np.abs(reference.evaluate(1.0)[0]), 1.0)


@pytest.mark.parametrize("name", ["amplitude", "frequency", "phase", "offset"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_sinusoid_raises_naming_the_field(name, value):
    fields = {"amplitude": 0.1, "frequency": 1.0, "phase": 0.0, "offset": 0.0, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must"):
        Sinusoid(**fields)


@pytest.mark.parametrize("components", [(), [], (0.1,), (Sinusoid(0.1, 1.0), "sin")])
def test_bad_components_raise(components):
    with pytest.raises(ValueError, match="components"):
        ReferenceTrajectory(components)
