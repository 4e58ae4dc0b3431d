"""The period's fast paths: padded candidate matrices, EPOS early stop in the world, torch-free
worker module."""

import subprocess
import sys

import numpy as np
import pytest

from dorl_runtime.config import ConfigError, ScenarioConfig, apply_overrides
from dorl_runtime.methods.selectors import make_selector
from dorl_runtime.env.selection import CandidatePlans, aggregate
from dorl_runtime.env.world import World
from dorl_runtime.epos.plans import PlanSet
from tests.test_env import synthetic_values

CFG = ScenarioConfig(drones=6, periods=3, grid={"rows": 4, "cols": 4}, timeslots=10, plans={"per_group": 8})


def _random_ones(rng, plans, dim, repeats=False):
    out = []
    for _ in range(plans):
        k = int(rng.integers(0, 7))
        idx = rng.choice(dim, size=k, replace=repeats)
        out.append(idx)
    return out


@pytest.mark.parametrize("repeats", [False, True])
def test_from_padded_is_from_ones(repeats):
    rng = np.random.default_rng(3)
    dim = 40
    ones = _random_ones(rng, 12, dim, repeats)
    costs = rng.random(12)
    cand = CandidatePlans.from_ones(ones, costs, dim)
    a, b = PlanSet.from_padded(cand.padded, cand.costs, dim), PlanSet.from_ones(ones, costs, dim)
    assert np.array_equal(a.as_dense(), b.as_dense())
    assert a.unit == b.unit
    assert np.array_equal(cand.dense(), b.as_dense())
    for l, o in enumerate(ones):
        assert np.array_equal(np.sort(cand.plan(l)), np.sort(o))


def test_from_padded_refuses_bad_matrices():
    with pytest.raises(ValueError, match="plan 1 has an index outside"):
        PlanSet.from_padded(np.array([[0, 1], [2, 41]]), [0.1, 0.2], 40)
    with pytest.raises(ValueError, match="sorted"):
        PlanSet.from_padded(np.array([[3, 1]]), [0.1], 40)
    with pytest.raises(ValueError, match="plans but"):
        PlanSet.from_padded(np.array([[0, 1]]), [0.1, 0.2], 40)
    with pytest.raises(ValueError, match="outside"):
        CandidatePlans.from_ones([np.array([-1])], [0.1], 40)


def test_book_groups_are_the_book_plans():
    w = World(CFG, synthetic_values(40, 16, 10))
    w.reset(seed=2)
    acts = np.array([0, 3, 8, 1, 1, 5])
    book = w.plans(acts)
    cands = book.candidate_groups(acts)
    for u, a in enumerate(acts):
        for l in range(CFG.plans.per_group):
            p = book.index(u, int(a), l)
            assert np.array_equal(np.sort(book.plan_ones(p)), cands[u].plan(l))
        assert np.array_equal(cands[u].costs, book.cost[book.index(u, int(a), 0) :][: CFG.plans.per_group])
    picks = [0] * CFG.drones
    assert aggregate(cands, picks).sum() == sum(len(book.plan_ones(book.index(u, int(a), 0))) for u, a in enumerate(acts))


def _iterations(cfg):
    w = World(cfg, synthetic_values(40, 16, 10), make_selector("epos", cfg))
    w.reset(seed=1)
    out = w.step(np.arange(cfg.drones) % 9)
    return out.selection["iterations"]


def test_world_epos_stops_early_by_default_and_runs_all_when_told():
    assert _iterations(CFG) < 40
    assert _iterations(apply_overrides(CFG, ["epos.converge_after=0"])) == 40
    assert _iterations(apply_overrides(CFG, ["epos.converge_after=0", "epos.iterations=7"])) == 7


def test_bad_epos_section_is_named():
    with pytest.raises(ConfigError, match="epos.iterations"):
        apply_overrides(CFG, ["epos.iterations=0"])
    with pytest.raises(ConfigError, match="epos.converge_after"):
        apply_overrides(CFG, ["epos.converge_after=-1"])


def test_worker_module_does_not_import_torch():
    code = "import sys, dorl_runtime.env.vecenv; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
