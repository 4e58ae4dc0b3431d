"""Cost functions: the reference's definitions against hand-computed values, and the two forms
agents decide with (`GlobalCost.direct`, `GlobalCost.from_moments`) against the definitions."""

import math

import numpy as np
import pytest

from dorl_runtime.epos import costs
from dorl_runtime.epos.costs import GlobalCost

X = np.array([1.0, 2.0, 3.0, 4.0])
ONES = np.ones(4)


def test_rmse_is_the_papers_root_mean_square_error():
    # d = (0, 1, 2, 3): mean of squares 14/4
    assert costs.rmse(X, ONES) == pytest.approx(math.sqrt(3.5))


def test_sqr_is_the_sum_of_squared_differences():
    assert costs.sqr(X, ONES) == 14.0


def test_var_is_the_population_variance_and_ignores_the_goal():
    # deviations from 2.5: ±0.5, ±1.5 -> (2·0.25 + 2·2.25)/4
    assert costs.var(X) == 1.25
    assert costs.var(X, np.zeros(4)) == 1.25


def test_epos_rmse_rescales_the_goal_to_the_responses_mean_and_std():
    # goal 2x: rescaled to x's mean 2.5 and std sqrt(1.25) it is x itself
    assert costs.epos_rmse(X, 2 * X) == pytest.approx(0.0, abs=1e-9)
    # a constant goal has no spread: it becomes the mean of x, so the cost is std(x)
    assert costs.epos_rmse(X, ONES) == pytest.approx(math.sqrt(1.25))


def test_xcorr_is_minus_the_pearson_correlation():
    assert costs.xcorr(X, X) == pytest.approx(-1.0)
    assert costs.xcorr(X, X[::-1]) == pytest.approx(1.0)
    assert costs.xcorr(X, np.array([1.0, -1.0, -1.0, 1.0])) == pytest.approx(0.0)


def test_rss_compares_unit_length_signals():
    assert costs.rss(np.array([3.0, 4.0]), np.array([6.0, 8.0])) == pytest.approx(0.0, abs=1e-9)
    assert costs.rss(np.array([1.0, 0.0]), np.array([0.0, 1.0])) == pytest.approx(2.0)


def test_local_costs_disc_index_pref():
    c = np.array([0.2, np.nan, 0.5])
    assert costs.local_costs("disc", c).tolist() == [0.2, 0.0, 0.5]  # NaN counts as 0 (reference)
    assert costs.local_costs("index", c).tolist() == [0.0, 1.0, 2.0]
    assert costs.local_costs("pref", c).tolist() == pytest.approx([0.8, 0.0, 0.5])
    with pytest.raises(ValueError, match="unknown local cost"):
        costs.local_costs("energy", c)


def test_unfairness_is_the_population_std_of_the_local_costs():
    local = np.array([1.0, 2.0, 3.0])
    u = costs.unfairness(local.sum(), (local**2).sum(), 3)
    assert u == pytest.approx(np.std(local)) == pytest.approx(math.sqrt(2 / 3))
    assert costs.unfairness(5.0, 5.0 * 5.0, 1) == 0.0  # one agent: no spread
    assert costs.local_cost_sum(6.0, 14.0, 3) == (2.0, pytest.approx(math.sqrt(2 / 3)))


def test_objective_weights_global_unfairness_and_local():
    g, dsum, dsq, n = 10.0, 6.0, 14.0, 3
    expected = 0.5 * 10.0 + 0.2 * math.sqrt(2 / 3) + 0.3 * 2.0
    assert costs.objective(g, dsum, dsq, n, 0.2, 0.3) == pytest.approx(expected)
    assert costs.objective(g, dsum, dsq, n, 0.0, 0.0) == g  # the global cost alone


def test_unknown_global_cost_and_missing_goal_are_refused():
    with pytest.raises(ValueError, match="unknown global cost"):
        GlobalCost.build("mse", ONES, 4)
    with pytest.raises(ValueError, match="needs a goal"):
        GlobalCost.build("rmse", None, 4)
    with pytest.raises(ValueError, match="goal has shape"):
        GlobalCost.build("rmse", np.ones(3), 4)
    assert GlobalCost.build("var", None, 4).direct(X) == 1.25


@pytest.mark.parametrize("name", costs.GLOBAL_COSTS)
def test_direct_form_equals_the_definition(name):
    rng = np.random.default_rng(1)
    goal = rng.normal(2, 1, 30)
    model = GlobalCost.build(name, goal, 30)
    xs = rng.normal(1, 2, (5, 30))
    got = model.direct(xs)
    assert got.shape == (5,)
    for x, v in zip(xs, got):
        assert v == pytest.approx(costs.DIRECT[name](x, goal), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("name", costs.GLOBAL_COSTS)
def test_moment_form_equals_the_definition(name):
    rng = np.random.default_rng(2)
    goal = rng.integers(0, 3, 40).astype(float)
    model = GlobalCost.build(name, goal, 40, integral=True)
    xs = rng.integers(0, 5, (6, 40)).astype(float)
    got = model.from_moments(*model.moments(xs))
    for x, v in zip(xs, got):
        assert v == pytest.approx(costs.DIRECT[name](x, goal), rel=1e-9, abs=1e-9)


def test_integral_model_needs_an_integer_goal():
    with pytest.raises(ValueError, match="integer-valued goal"):
        GlobalCost.build("rmse", np.array([0.5, 1.0]), 2, integral=True)


def test_direct_form_sums_left_to_right_like_the_reference():
    # 1e16 + 1 loses the one, twenty times over, left to right; numpy's pairwise sum keeps some
    x = np.array([1e16] + [1.0] * 20 + [-1e16])
    assert costs.seq_sum(x) == 0.0
    assert x.sum() != 0.0
