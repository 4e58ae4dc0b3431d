"""The in-memory engine: faults that deliver eventually change nothing; crashes are survived."""

import time

import pytest

from dorl_runtime.epos.engine import CoreEngine, Faults, run_cores
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.testing import check_result, random_problem

PROBLEM = random_problem(15, 5, 12, seed=1)
CONFIG = EposConfig(iterations=8, alpha=0.1, beta=0.2)


@pytest.fixture(scope="module")
def baseline():
    return run_cores(PROBLEM, CONFIG)


@pytest.mark.parametrize(
    "faults",
    [
        Faults(delay=0.01, seed=1),  # reorders
        Faults(duplicate=0.3, seed=2),
        Faults(drop=0.3, seed=3),  # dropped, then redelivered late
        Faults(drop=0.2, duplicate=0.2, delay=0.02, seed=4),
    ],
    ids=["reorder", "duplicate", "drop-redeliver", "all"],
)
def test_faults_that_deliver_eventually_change_nothing(baseline, faults):
    engine = CoreEngine(PROBLEM, CONFIG, faults=faults)
    result = engine.run()
    assert result.selected == baseline.selected
    assert result.global_cost == baseline.global_cost
    # the cores sent no more, except a finished parent answering a duplicate of a last response
    assert 0 <= result.messages - baseline.messages <= engine.stats.duplicated
    assert engine.stats.delivered >= result.messages


def test_lost_messages_are_recovered_by_timeout_resends(baseline):
    # GIVEN a bus that loses a fifth of the messages for good, and cores that time out
    config = EposConfig(iterations=8, alpha=0.1, beta=0.2, timeout=0.05)
    engine = CoreEngine(PROBLEM, config, faults=Faults(drop=0.2, redeliver=False, seed=5), max_events=500_000)
    result = engine.run()
    # THEN the resends carry the run to the same end
    assert result.selected == baseline.selected
    assert engine.stats.dropped > 0 and engine.stats.stalls > 0
    assert result.messages > baseline.messages


@pytest.mark.parametrize("crashes", [{9: 0.0105}, {14: 0.003}, {0: 0.02, 5: 0.04}], ids=["inner", "root", "two"])
def test_crashed_agents_leave_and_the_survivors_finish(crashes):
    config = EposConfig(iterations=8, timeout=0.05)
    engine = CoreEngine(PROBLEM, config, crashes=crashes)
    result = engine.run()
    assert engine.stats.views >= 1
    assert result.iterations == 8
    for aid in crashes:
        assert result.final[aid] == -1
    assert sum(s >= 0 for s in result.final) == PROBLEM.agents - len(crashes)
    check_result(PROBLEM, config, result)  # the global response sums exactly the survivors' plans


def test_a_stalled_run_is_an_error_not_a_hang():
    with pytest.raises(ValueError, match="timeout"):
        CoreEngine(PROBLEM, CONFIG, crashes={3: 0.0})
    with pytest.raises(RuntimeError, match="stalled"):
        run_cores(PROBLEM, CONFIG, faults=Faults(drop=0.5, redeliver=False, seed=1))


def test_a_thousand_agents_through_the_cores():
    problem = random_problem(1000, 4, 32, seed=0)
    t0 = time.perf_counter()
    result = run_cores(problem, EposConfig(iterations=3))
    assert time.perf_counter() - t0 < 60
    check_result(problem, EposConfig(iterations=3), result, agents=1000)
    assert result.global_cost[-1] <= result.global_cost[0]


def test_warm_view_changes_keep_the_selections():
    # GIVEN an inner agent that crashes in the second iteration, and warm view changes
    config = EposConfig(iterations=8, timeout=0.05)
    engine = CoreEngine(PROBLEM, config, crashes={9: 0.0105}, warm_views=True)
    result = engine.run()
    assert engine.stats.views == 1
    check_result(PROBLEM, config, result)
    # THEN no survivor re-selects in the view's first iteration, so from there on the global
    # cost only falls (α = β = 0), starting from the survivors' current response
    costs = result.global_cost
    assert all(b <= a + 1e-12 for a, b in zip(costs[1:], costs[2:]))
    assert costs[-1] < costs[0]


def test_subtree_size_on_the_wire_is_the_senders_subtree():
    from dorl_runtime.epos.messages import Up

    engine = CoreEngine(PROBLEM, EposConfig(iterations=3))
    sizes: dict[int, set[int]] = {}
    send = engine._send

    def spy(eff):
        if isinstance(eff.message, Up):
            sizes.setdefault(eff.message.sender, set()).add(eff.message.subtree_size)
        send(eff)

    engine._send = spy
    engine.run()
    assert all(len(s) == 1 for s in sizes.values())  # the same in every iteration
    assert sizes[0] == {1} and sizes[13] == {7}  # a leaf; a child of the root (15 agents)
