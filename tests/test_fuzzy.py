"""Tests of fmu_src.fuzzy: Gaussian grids, the fuzzy basis (10) and rule tables (7)-(8)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fmu_src.fuzzy import FuzzyBasis, GaussianGrid, RuleTable, linguistic_labels

GRIDS = {
    "paper 5^4": GaussianGrid.paper(),
    "3^4": GaussianGrid.evenly_spaced(n_inputs=4, count=3, span=1.0, width=0.5),
    "2^3": GaussianGrid.evenly_spaced(n_inputs=3, count=2, span=0.3, width=0.2),
    "unequal 2x4x3": GaussianGrid(centres=((-1.0, 1.0), (-0.5, 0.0, 0.2, 0.9), (0.0, 0.3, 0.6)),
                                  widths=((0.7, 1.1), (0.3, 0.2, 0.4, 0.5), (0.25, 0.25, 0.5))),
    "single input": GaussianGrid(centres=((-1.0, 0.0, 2.0),), widths=((1.0, 0.5, 2.0),)),
}


@pytest.mark.parametrize("name", list(GRIDS))
def test_basis_is_a_partition_of_unity_equal_to_the_explicit_product_form(name):
    grid = GRIDS[name]
    basis = FuzzyBasis(grid)
    rng = np.random.default_rng(1)
    out = np.empty(basis.n_rules)
    for _ in range(20):
        x = rng.normal(scale=0.8, size=grid.n_inputs)
        xi = basis.evaluate(x, out=out)
        assert xi is out
        assert xi.shape == (grid.n_rules,)
        assert (xi >= 0.0).all()
        assert xi.sum() == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(xi, basis.product_form(x), rtol=1e-12, atol=1e-300)


def test_rule_order_is_row_major_first_input_most_significant():
    grid = GaussianGrid(centres=((0.0, 10.0), (0.0, 10.0, 20.0)), widths=((1.0, 1.0), (1.0, 1.0, 1.0)))
    xi = FuzzyBasis(grid).evaluate(np.array([10.0, 20.0]))
    # x1 sits on set 1, x2 on set 2: rule index 1 * 3 + 2.
    assert int(np.argmax(xi)) == np.ravel_multi_index((1, 2), grid.counts) == 5
    assert xi[5] > 0.99


def test_basis_survives_memberships_that_underflow():
    grid = GaussianGrid(centres=((0.0, 1.0), (0.0, 1.0, 2.0)), widths=((0.01,) * 2, (0.01,) * 3))
    xi = FuzzyBasis(grid).evaluate(np.array([50.0, -30.0]))
    assert np.isfinite(xi).all() and xi.sum() == pytest.approx(1.0)
    assert int(np.argmax(xi)) == np.ravel_multi_index((1, 0), grid.counts)


def test_basis_rejects_the_wrong_number_of_inputs():
    with pytest.raises(ValueError, match="x"):
        FuzzyBasis(GaussianGrid.paper()).evaluate(np.zeros(3))


def test_paper_grid_and_labels():
    grid = GaussianGrid.paper()
    assert grid.n_inputs == 4 and grid.n_rules == 625
    np.testing.assert_allclose(grid.centres[2], (-0.4, -0.2, 0.0, 0.2, 0.4), rtol=0, atol=1e-15)
    assert grid.widths[3] == (1.0,) * 5
    assert grid.labels(0) == ("NB", "NS", "ZE", "PS", "PB")
    assert linguistic_labels(2) == ("N", "P")
    assert linguistic_labels(3) == ("N", "ZE", "P")
    assert linguistic_labels(7) == ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
    assert linguistic_labels(4) == ("A1", "A2", "A3", "A4")


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(centres=((0.0,),), widths=((0.0,),)), r"widths\[0\].*> 0"),
    (dict(centres=((0.0, math.nan),), widths=((1.0, 1.0),)), r"centres\[0\].*finite"),
    (dict(centres=((0.0, 1.0),), widths=((1.0,),)), r"widths\[0\].*one width per centre"),
    (dict(centres=((0.0,), (1.0,)), widths=((1.0,),)), "widths: need one tuple per input"),
])
def test_grid_validation_names_the_parameter_and_rule(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        GaussianGrid(**kwargs)


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(n_inputs=0, count=5, span=0.4, width=1.0), "n_inputs"),
    (dict(n_inputs=4, count=1, span=0.4, width=1.0), "count: must be an integer >= 2"),
    (dict(n_inputs=4, count=5, span=-0.4, width=1.0), "span: must be finite and > 0"),
    (dict(n_inputs=4, count=5, span=0.4, width=0.0), "width: must be finite and > 0"),
])
def test_evenly_spaced_validation(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        GaussianGrid.evenly_spaced(**kwargs)


def _two_input_grid():
    # x1: N at -1, P at +1 (sigma 1); x2: N ZE P at -1, 0, 1 (sigma 1).
    return GaussianGrid(centres=((-1.0, 1.0), (-1.0, 0.0, 1.0)), widths=((1.0, 1.0), (1.0, 1.0, 1.0)))


def test_rule_table_reproduces_a_hand_computed_output_of_8():
    grid = GaussianGrid(centres=((-1.0, 1.0), (-1.0, 1.0)), widths=((1.0, 1.0), (1.0, 1.0)))
    table = RuleTable(grid, ["IF x1 is N and x2 is N THEN 1",
                             "IF x1 is N and x2 is P THEN 2",
                             "IF x1 is P THEN 4"])
    np.testing.assert_array_equal(table.consequents(), [1.0, 2.0, 4.0, 4.0])
    # At x = (0, 1): mu1 = (e^-0.5, e^-0.5), mu2 = (e^-2, 1).  Rule degrees
    # (e^-2.5, e^-0.5, e^-2.5, e^-0.5) with consequents (1, 2, 4, 4), so (8) is
    # (e^-2.5 * 5 + e^-0.5 * 6) / (2 e^-2.5 + 2 e^-0.5) = (5 e^-2 + 6) / (2 e^-2 + 2).
    expected = (5.0 * math.exp(-2.0) + 6.0) / (2.0 * math.exp(-2.0) + 2.0)
    assert table.output([0.0, 1.0]) == pytest.approx(expected, rel=1e-14)


def test_rule_table_omitted_inputs_match_any_set_and_later_rules_override():
    grid = _two_input_grid()
    table = RuleTable(grid, ["IF x2 is ZE THEN 2.5", "if X1 is P and x2 is ze then u is -1e-1"],
                      input_names=("angle", "rate"), default=7.0)
    expected = np.array([[7.0, 2.5, 7.0], [7.0, -0.1, 7.0]]).reshape(-1)
    np.testing.assert_array_equal(table.consequents(), expected)
    named = RuleTable(grid, ["IF rate is ZE THEN 2.5", "IF angle is P and rate is ZE THEN -0.1"],
                      input_names=("angle", "rate"), default=7.0)
    np.testing.assert_array_equal(named.consequents(), expected)


@pytest.mark.parametrize("rule, fragment", [
    ("IF x3 is N THEN 1", "unknown input 'x3'"),
    ("IF x1 is ZE THEN 1", "unknown label 'ZE' for input 'x1'"),
    ("IF x1 is N and x1 is P THEN 1", "appears twice"),
    ("IF x1 is N THEN big", "expected 'IF <input> is <label>"),
    ("x1 is N THEN 1", "expected 'IF <input> is <label>"),
])
def test_rule_table_rejects_bad_rules(rule, fragment):
    with pytest.raises(ValueError, match=fragment):
        RuleTable(_two_input_grid(), [rule])


@pytest.mark.parametrize("grid", [
    GaussianGrid.paper(),
    GaussianGrid.evenly_spaced(n_inputs=6, count=3, span=0.4, width=0.5),  # paired, then chained
    GaussianGrid.evenly_spaced(n_inputs=2, count=4, span=1.0, width=0.2),  # one paired stage
    GaussianGrid(centres=((0.0, 1.0), (0.0, 1.0, 2.0), (0.5,)), widths=((1.0, 1.0), (1.0, 1.0, 1.0), (0.3,))),
    GaussianGrid.evenly_spaced(n_inputs=1, count=4, span=1.0, width=0.2),
])
def test_matching_degrees_over_their_total_are_the_basis(grid):
    basis = FuzzyBasis(grid)
    rng = np.random.default_rng(3)
    degrees = np.empty(basis.n_rules)
    for _ in range(20):
        x = rng.normal(scale=0.6, size=grid.n_inputs)
        total = basis.matching_degrees(list(x), degrees)
        assert degrees.max() <= 1.0 and degrees.min() >= 0.0
        assert total == pytest.approx(degrees.sum(), rel=1e-13)
        np.testing.assert_allclose(degrees / total, basis.product_form(x), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(basis.evaluate(x), basis.product_form(x), rtol=1e-12, atol=1e-300)


def test_matching_degrees_fall_back_to_the_rescaled_basis_on_underflow():
    basis = FuzzyBasis(GaussianGrid.evenly_spaced(n_inputs=4, count=5, span=0.4, width=0.01))
    degrees = np.empty(basis.n_rules)
    x = [3.0, -3.0, 3.0, 3.0]  # every membership underflows to 0
    assert basis.matching_degrees(x, degrees) == 1.0
    assert degrees.sum() == pytest.approx(1.0)
    assert degrees.argmax() == np.ravel_multi_index((4, 0, 4, 4), basis.counts)
