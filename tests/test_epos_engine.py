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
