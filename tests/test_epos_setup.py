"""The sparse fast path's per-period set-up (issue 11): the tree's tables shared between runs of
one shape, and all agents' plans laid out in one stacked pass, change no bit of what it selects."""

import dataclasses

import numpy as np
import pytest

from dorl_runtime.epos import fast_sparse
from dorl_runtime.epos.costs import local_costs
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.kernels import PlanBatch
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem
from dorl_runtime.epos.testing import random_problem


def drone_like(agents: int, plans: int, dim: int, seed: int, ids=()) -> EposProblem:
    """Unit plans, the same count per agent, of different widths (what the drones offer)."""
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(agents):
        ones = [rng.choice(dim, int(rng.integers(1, max(2, dim // 3))), replace=False) for _ in range(plans)]
        costs = np.round(rng.random(plans), 2)
        costs[rng.random(plans) < 0.1] = np.nan  # local costs map NaN to 0 (disc, pref)
        sets.append(PlanSet.from_ones(ones, costs, dim))
    return EposProblem(plans=tuple(sets), goal=rng.integers(0, 3, dim).astype(np.float64), ids=ids)


def assert_same(a, b):
    assert a.selected == b.selected
    assert a.global_cost == b.global_cost
    assert a.local_cost == b.local_cost
    assert a.unfairness == b.unfairness
    assert np.array_equal(a.global_response, b.global_response)


@pytest.mark.parametrize("local", ["disc", "pref", "index"])
@pytest.mark.parametrize("global_cost", ["rmse", "sqr", "var", "xcorr"])
def test_stacked_batches_equal_plan_batch_build(local, global_cost):
    problem = drone_like(13, 7, 40, seed=len(local) + len(global_cost))
    run = fast_sparse.SparseRun(problem, EposConfig(global_cost=global_cost, local_cost=local))
    shape = fast_sparse._shape(tuple(problem.ids), 2, problem.dim)
    plans = [problem.plans[i] for i in shape.pidx]
    layout = run.model if run.model.integral else fast_sparse.GlobalCost.build(
        global_cost, problem.goal, problem.dim, integral=True)
    stacked, peak = fast_sparse._stacked_batches(plans, local, layout, shape, problem.dim)
    assert peak == 1.0
    for gs, (batch, cols) in zip(shape.groups, stacked):
        ref = PlanBatch.build(plans[gs.a : gs.b], [local_costs(local, p.costs) for p in plans[gs.a : gs.b]], layout)
        for name in ("local", "s1", "s2", "sw"):
            got, want = getattr(batch, name), getattr(ref, name)
            assert got.shape == want.shape and np.array_equal(got, want), name
            assert np.array_equal(np.signbit(got), np.signbit(want)), name  # the same bits, zeros too
        assert batch.valid is None and batch.val is None and ref.valid is None and ref.val is None
        # the same plans: wider padding (column D) only
        k = ref.flat_idx.shape[2]
        assert np.array_equal(batch.flat_idx[:, :, :k], ref.flat_idx)
        assert np.all(cols[:, :, k:] == problem.dim)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("beta", [0.0, 0.4])
def test_stacked_layout_selects_what_the_per_group_layout_selects(seed, beta, monkeypatch):
    ids = tuple(range(20, 20 + 3 * 17, 3))[: 11 + seed]
    problem = drone_like(len(ids), 9, 60, seed=seed, ids=ids)
    config = EposConfig(global_cost=("rmse", "var", "xcorr")[seed % 3], beta=beta, iterations=15, seed=seed,
                        converge_after=2 if seed % 2 else None, children=1 + seed % 3)
    stacked = run_fast(problem, config, measure_bytes=True)
    monkeypatch.setattr(fast_sparse, "_stacked_batches", lambda *a: None)
    per_group = run_fast(problem, config, measure_bytes=True)
    assert_same(stacked, per_group)
    assert stacked.bytes == per_group.bytes


def test_reused_shape_gives_what_a_fresh_one_gives():
    """Runs of one shape share the tree's tables: a run after others of that shape (other plans,
    goals and seeds) selects what it selects with the tables built afresh, and the cores."""
    problems = [drone_like(16, 12, 80, seed=s) for s in range(4)]
    config = EposConfig(iterations=20, converge_after=2)
    first = [run_fast(p, dataclasses.replace(config, seed=s)) for s, p in enumerate(problems)]
    fast_sparse._SHAPES.clear()
    again = [run_fast(p, dataclasses.replace(config, seed=s)) for s, p in reversed(list(enumerate(problems)))]
    for a, b in zip(first, reversed(again)):
        assert_same(a, b)
    assert first[2].selected == run_cores(problems[2], dataclasses.replace(config, seed=2)).selected


def test_shared_tables_are_read_only():
    problem = drone_like(9, 5, 30, seed=3)
    run_fast(problem, EposConfig(iterations=5))
    shape = fast_sparse._shape(tuple(problem.ids), 2, problem.dim)
    for arr in (shape.path, shape.n_full, shape.tree.children, shape.groups[0].combo_pad, shape.groups[0].rows):
        with pytest.raises(ValueError):
            arr[...] = 0


def test_layouts_it_does_not_fit_take_the_per_group_build():
    shape = fast_sparse._shape(tuple(range(6)), 2, 20)
    ragged = random_problem(6, 5, 20, seed=1, ragged=True)
    counts = [len(p) for p in ragged.plans]
    assert len(set(counts)) > 1
    model = ragged.model(EposConfig())
    assert fast_sparse._stacked_batches(list(ragged.plans), "disc", model, shape, 20) is None
    twos = EposProblem(plans=tuple(PlanSet.from_ones([[1, 1, 3], [2]], [0.1, 0.2], 20) for _ in range(6)),
                       goal=np.zeros(20))
    assert fast_sparse._stacked_batches(list(twos.plans), "disc", twos.model(EposConfig()), shape, 20) is None
    goal = np.zeros(20)
    goal[4] = -0.0
    unit = drone_like(6, 3, 20, seed=2)
    neg = EposProblem(plans=unit.plans, goal=goal)
    assert fast_sparse._stacked_batches(list(neg.plans), "disc", neg.model(EposConfig()), shape, 20) is None
    assert fast_sparse._stacked_batches(list(unit.plans), "disc", unit.model(EposConfig()), shape, 20) is not None
    # and they still select what the cores select
    for p in (ragged, twos, neg):
        assert run_fast(p, EposConfig(iterations=6)).selected == run_cores(p, EposConfig(iterations=6)).selected
