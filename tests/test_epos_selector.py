"""EposSelector behind the world model's PlanSelector seam."""

import numpy as np
import pytest

from dorl_runtime.env.selection import CandidatePlans, PlanSelector, RandomSelector, aggregate
from dorl_runtime.epos.selector import EposSelector


def _candidates(drones=12, plans=16, cells=16, slots=10, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(drones):
        ones = []
        for _ in range(plans):
            t = np.arange(int(rng.integers(2, slots)))
            ones.append(rng.integers(0, cells) * slots + t)
        out.append(CandidatePlans.from_ones(tuple(ones), np.round(rng.random(plans) * 0.5, 3), cells * slots))
    goal = (rng.random(cells * slots) < 0.3).astype(float)
    return out, goal


def _rmse(cands, goal, idx):
    return float(np.sqrt(np.mean((aggregate(cands, idx) - goal) ** 2)))


def test_is_a_plan_selector_and_reports_measurements():
    cands, goal = _candidates()
    sel = EposSelector()
    assert isinstance(sel, PlanSelector)
    res = sel.select(cands, goal, seed=3)
    assert len(res.indices) == len(cands)
    assert all(0 <= i < len(c) for i, c in zip(res.indices, cands))
    assert res.info["global_cost"] == pytest.approx(_rmse(cands, goal, res.indices))
    assert res.info["iterations"] == 40
    assert res.info["messages"] == 40 * 2 * (len(cands) - 1)
    assert res.info["bytes"] > 0
    assert res.info["global_cost"] <= res.info["initial_global_cost"]


def test_coordinates_better_than_random_and_is_deterministic():
    cands, goal = _candidates(seed=5)
    epos = EposSelector(iterations=20)
    a, b = epos.select(cands, goal, seed=1), epos.select(cands, goal, seed=1)
    assert a.indices == b.indices
    rand = np.mean([_rmse(cands, goal, RandomSelector().select(cands, goal, seed=s).indices) for s in range(20)])
    assert a.info["global_cost"] < rand


def test_per_drone_beta_and_engines_agree():
    cands, goal = _candidates(drones=9, seed=2)
    betas = tuple(np.linspace(0.1, 0.8, 9))
    fast = EposSelector(beta=betas, iterations=10).select(cands, goal, seed=4)
    cores = EposSelector(beta=betas, iterations=10, engine="cores").select(cands, goal, seed=4)
    assert fast.indices == cores.indices
    assert fast.info["bytes"] == cores.info["bytes"]


def test_bad_configuration_is_refused_up_front():
    with pytest.raises(ValueError, match="global_cost"):
        EposSelector(global_cost="mse")
    with pytest.raises(ValueError, match="engine"):
        EposSelector(engine="gpu")
