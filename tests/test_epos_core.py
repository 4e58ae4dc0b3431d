"""The sans-I/O agent core, driven through the in-memory engine and by hand."""

import subprocess
import sys

import numpy as np
import pytest

from dorl_runtime.epos.core import EposAgent, LocalProtocolError
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.messages import Deliver, Down, Phase, Rejected, Send, Start, Up
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.rng import agent_rng
from dorl_runtime.epos.testing import brute_force, check_result, random_problem, separable_problem


def test_core_imports_no_io():
    code = (
        "import sys, dorl_runtime.epos.core, dorl_runtime.epos.engine, dorl_runtime.epos.fast\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'asyncio', 'torch'))\n"
        "print(','.join(bad))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "", f"the EPOS core pulled in {proc.stdout.strip()}"


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("gc", ["rmse", "sqr"])
def test_finds_the_optimum_of_separable_instances(seed, gc):
    # GIVEN agents whose plans touch disjoint cells: the optimum is every agent's own best
    rng = np.random.default_rng(seed)
    problem = separable_problem(int(rng.integers(3, 7)), int(rng.integers(2, 6)), seed=seed)
    best, _ = brute_force(problem, gc)
    result = run_cores(problem, EposConfig(global_cost=gc, iterations=5, seed=seed))
    assert result.global_cost[-1] == pytest.approx(best, abs=1e-12)


def test_never_beats_brute_force_and_usually_matches_it():
    hits = 0
    for seed in range(30):
        rng = np.random.default_rng(seed)
        problem = random_problem(int(rng.integers(3, 7)), int(rng.integers(2, 6)), 6, seed=seed)
        best, _ = brute_force(problem, "rmse")
        result = run_cores(problem, EposConfig(iterations=20, seed=seed))
        assert result.global_cost[-1] >= best - 1e-12
        hits += result.global_cost[-1] <= best + 1e-12
    assert hits >= 24, f"EPOS reached the optimum on only {hits}/30 tiny instances"


@pytest.mark.parametrize("gc", ["rmse", "sqr", "var", "epos-rmse", "xcorr", "rss"])
@pytest.mark.parametrize("kind", ["sparse", "dense"])
def test_global_cost_never_increases_without_local_weights(gc, kind):
    for seed in range(6):
        problem = random_problem(3 + seed, 4, 8, kind=kind, seed=seed, ragged=True)
        result = run_cores(problem, EposConfig(global_cost=gc, local_cost="index", iterations=15, seed=seed,
                                               children=1 + seed % 3))
        costs = np.array(result.global_cost)
        assert np.all(np.diff(costs) <= 1e-12 * np.maximum(1.0, np.abs(costs[:-1]))), costs


def test_same_seed_same_selections_and_seeds_break_ties():
    # identical plans: every choice is a tie, so only the seed decides
    problem = random_problem(9, 4, 6, seed=3)
    twins = type(problem)(plans=tuple(type(p).from_ones([p.idx[0][p.idx[0] < 6]] * 4, p.costs * 0, 6)
                                      for p in problem.plans), goal=problem.goal)
    a = run_cores(twins, EposConfig(iterations=6, seed=1))
    b = run_cores(twins, EposConfig(iterations=6, seed=1))
    c = run_cores(twins, EposConfig(iterations=6, seed=2))
    assert a.selected == b.selected and a.global_cost == b.global_cost
    assert a.selected != c.selected


@pytest.mark.parametrize("agents", [1, 2, 7, 16, 31])
@pytest.mark.parametrize("children", [1, 2, 3])
def test_messages_and_consistency(agents, children):
    problem = random_problem(agents, 5, 12, seed=agents)
    config = EposConfig(iterations=7, children=children, alpha=0.1, beta=0.2)
    result = run_cores(problem, config)
    check_result(problem, config, result, agents=agents)
    assert result.bytes > 0 or agents == 1


def test_per_agent_beta_and_early_stop():
    problem = random_problem(10, 6, 10, seed=4)
    betas = tuple(np.linspace(0.1, 0.8, 10))
    result = run_cores(problem, EposConfig(beta=betas, iterations=40, converge_after=3))
    assert result.iterations < 40
    assert result.global_cost[-1] == result.global_cost[-2] == result.global_cost[-3]
    with pytest.raises(ValueError, match="one per agent"):
        EposConfig(beta=(0.1, 0.2)).weights(10)


def _agent(aid=1, members=(0, 1, 2), **kw):
    problem = random_problem(3, 3, 4, seed=0)
    config = EposConfig(iterations=2, **kw)
    return EposAgent(aid, problem.plans[aid % 3], config=config, model=problem.model(config), members=members,
                     rng=agent_rng(0, aid))


def test_leaf_reports_up_on_start_and_refuses_misuse():
    leaf = _agent(0)  # members 0,1,2: 2 is the root with children 1 and 0
    effects = leaf.handle(Start())
    sends = [e for e in effects if isinstance(e, Send)]
    assert len(sends) == 1 and sends[0].to == 2 and isinstance(sends[0].message, Up)
    assert leaf.phase is Phase.WAIT_DOWN
    with pytest.raises(LocalProtocolError, match="started twice"):
        leaf.handle(Start())
    with pytest.raises(LocalProtocolError, match="not in the membership"):
        _agent(7)


def test_foreign_and_stale_messages_are_fenced():
    leaf = _agent(0)
    leaf.handle(Start())
    g = np.zeros(4)
    wrong_run = Down(9, 0, 0, 2, 3, True, False, g, 0.0, 0.0)
    wrong_sender = Down(0, 0, 0, 1, 3, True, False, g, 0.0, 0.0)
    stale = Down(0, 0, -1, 2, 3, True, False, g, 0.0, 0.0)
    out = leaf.handle(Deliver(wrong_run)) + leaf.handle(Deliver(wrong_sender)) + leaf.handle(Deliver(stale))
    reasons = [e.reason for e in out if isinstance(e, Rejected)]
    assert any("run 9" in r for r in reasons) and any("not the parent" in r for r in reasons)
    assert leaf.phase is Phase.WAIT_DOWN and leaf.iteration == 0
