"""Failures during a run, with real processes and signals: a killed agent, a frozen one, the root.

The survivors notice through liveliness (1 s lease), agree on a new view, finish the run, and a
frozen agent that is thawed takes part in the next run.
"""

from __future__ import annotations

import asyncio

import pytest

from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.faults import parse_plan
from dorl_runtime.swarm.orchestrator import Swarm
from dorl_runtime.swarm.spec import SwarmSpec
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(150)
AGENTS = 8


def _run(spec: SwarmSpec, runs: int):
    async def go():
        async with Swarm(spec) as sw:
            return [await sw.run() for _ in range(runs)]

    return asyncio.run(go())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("faults") / "ds", agents=AGENTS, plans=12, dim=64, seed=5)


def test_kill_and_freeze_during_a_run(dataset):
    # GIVEN a plan that kills one agent early and freezes another for 2.5 s later in the run
    plan = parse_plan({"seed": 3, "fault": [
        {"action": "kill", "at_iteration": 3, "agents": [2]},
        {"action": "freeze", "at_s": 0.2, "agents": [5], "duration_s": 2.0},
    ]}, list(range(AGENTS)))
    # Enough iterations that the run outlasts the freeze's detection (about one lease).
    cfg = EposConfig(iterations=300, seed=1, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=90)
    first, second = _run(spec, 2)
    # THEN the first run completes with the six survivors in epoch 2 (two departures)
    assert first.completed
    assert first.survivors == [0, 1, 3, 4, 6, 7]
    kill, freeze = first.faults
    assert kill.applied_t is not None and freeze.applied_t is not None
    assert kill.detect_s is not None and kill.detect_s < 1.0  # a dead socket is seen at once
    assert freeze.detect_s is not None and 0.5 < freeze.detect_s < 5.0  # the lease runs out
    assert freeze.repair_s is not None
    assert max(first.epochs) == 2 and len(first.final) == 6
    assert len(first.global_cost) >= cfg.iterations  # a repaired iteration may be redone
    # AND the thawed agent is back for the next run; the killed one is not
    assert second.completed and second.survivors == [0, 1, 3, 4, 5, 6, 7]
    assert second.messages == 2 * (7 - 1) * cfg.iterations


def test_root_killed_and_restarted(dataset):
    plan = parse_plan({"fault": [
        {"action": "kill", "at_iteration": 2, "agents": ["root"], "duration_s": 0.2},
    ]}, list(range(AGENTS)))
    cfg = EposConfig(iterations=200, seed=2, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=60)
    first, second = _run(spec, 2)
    assert first.completed and first.survivors == list(range(AGENTS - 1))  # 7 was the root
    assert first.faults[0].targets == [AGENTS - 1]
    # the restarted root (a new incarnation) rejoins for run 1 and is the root again
    assert second.completed and second.survivors == list(range(AGENTS))


@pytest.mark.slow
def test_fault_experiment_random_victims(tmp_path):
    """A longer experiment (deselected by default): 16 agents, three seeded random victims —
    one killed and restarted, one frozen and thawed, one killed for good — over three runs."""
    ds = write_synthetic_dataset(tmp_path / "ds16", agents=16, plans=16, dim=96, seed=9)
    plan = parse_plan({"seed": 21, "fault": [
        {"action": "kill", "at_iteration": 5, "random": 1, "duration_s": 0.5},
        {"action": "freeze", "at_s": 1.0, "random": 1, "duration_s": 2.0},
        {"action": "kill", "run": 1, "at_iteration": 10, "random": 1},
    ]}, list(range(16)))
    cfg = EposConfig(iterations=300, seed=3, timeout=1.0)
    spec = SwarmSpec(str(ds), list(range(16)), cfg, faults=plan, run_timeout_s=120)
    reports = _run(spec, 3)
    assert all(r.completed for r in reports)
    for r in reports[:2]:
        assert all(f.applied_t is not None for f in r.faults)
        assert r.fault_free_global_cost is not None
    assert len(reports[2].survivors) == 15


def test_faults_land_when_planned_and_unreached_ones_say_so(dataset):
    # GIVEN a kill planned at iteration 20, and two faults the run never reaches
    k = 20
    plan = parse_plan({"fault": [
        {"action": "kill", "at_iteration": k, "agents": [1]},
        {"action": "kill", "at_iteration": 10_000, "agents": [2]},
        {"action": "freeze", "at_s": 3_600, "agents": [3]},
    ]}, list(range(AGENTS)))
    cfg = EposConfig(iterations=150, seed=4, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=90)
    (report,) = _run(spec, 1)
    out = report.to_json()
    kill, late, frozen = out["faults"]
    # THEN the kill landed at iteration k, give or take the iteration in flight
    assert kill["applied"] and kill["in_run"] is True
    assert abs(kill["landed_iteration"] - k) <= 1, kill
    assert kill["landed_s"] is not None and 0 < kill["landed_s"] < report.wall_s
    # AND the faults never reached are reported as such, with the reason
    for f in (late, frozen):
        assert f["applied"] is False and f["reason"].startswith("not reached"), f
    assert report.completed and report.stop_reason == "completed"
    assert report.survivors == [0, 2, 3, 4, 5, 6, 7]
    # AND every figure says what it counts: selections keyed by agent id, the dead agent's
    # selections unknown (not -1), its messages named as not counted
    assert out["members"] == list(range(AGENTS)) and out["selected_agents"] == list(range(AGENTS))
    by_agent = out["selected_by_agent"]
    assert set(by_agent) == {str(a) for a in range(AGENTS)}
    assert all(p is None for p in by_agent["1"])
    assert by_agent["0"] == [row[0] for row in report.selected]
    assert out["messages_uncounted_agents"] == [1]
    assert out["fault_free_agents"] == list(range(AGENTS))
    assert out["cost_vs_fault_free_agents"] == report.survivors
    assert out["fault_free_survivors_global_cost"] is not None


def test_losing_half_the_swarm_ends_with_lost_majority(dataset):
    # GIVEN a plan that kills half the swarm at iteration 5 (the root, 7, stays)
    plan = parse_plan({"fault": [{"action": "kill", "at_iteration": 5, "agents": [0, 1, 2, 3]}]},
                      list(range(AGENTS)))
    cfg = EposConfig(iterations=300, seed=6, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=80)
    (report,) = _run(spec, 1)
    # THEN the run stops soon (not at the run timeout), says why, and keeps what it reached
    assert not report.completed
    assert report.stop_reason.startswith("lost majority"), report.stop_reason
    assert report.wall_s < 40
    assert report.iterations_reached >= 5 and len(report.global_cost) >= 5
    assert report.survivors == [4, 5, 6, 7]
    assert report.to_json()["faults"][0]["applied"] is True


def test_fault_free_cost_is_over_the_agents_that_ran(dataset):
    # GIVEN a swarm of 4 of the folder's 8 agents, with a fault (never reached) so that the
    # fault-free reference is computed
    from dorl_runtime.swarm.orchestrator import fault_free_cost

    plan = parse_plan({"fault": [{"action": "kill", "at_iteration": 10_000, "agents": [1]}]}, list(range(AGENTS)))
    cfg = EposConfig(iterations=40, seed=8, timeout=1.0)
    spec = SwarmSpec(str(dataset), list(range(4)), cfg, faults=plan, run_timeout_s=60)
    (report,) = _run(spec, 1)
    # THEN the reference is EPOS over the same four agents, not over the whole folder
    assert report.completed and report.fault_free_agents == list(range(4))
    four = fault_free_cost(str(dataset), None, None, cfg, tuple(range(4)))
    assert report.fault_free_global_cost == four
    assert four != fault_free_cost(str(dataset), None, None, cfg, tuple(range(AGENTS)))
    assert report.global_cost[-1] == four  # no fault landed: the swarm is its own reference
    assert report.cost_vs_fault_free() == 0.0
