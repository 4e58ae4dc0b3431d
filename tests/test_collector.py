"""The orchestrator's verdict on a run whose members are isolated (swarm/collector.py): at once
when some are gone, only after a grace for a heal when every member is still alive."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from dorl_runtime.swarm.collector import LAPSE_GRACE_S, RunCollector


def _collector(alive: list[int]) -> RunCollector:
    rc = RunCollector(None, SimpleNamespace(run=3), [0, 1, 2], None, None, timeout_s=60.0)
    rc.alive = lambda: alive
    return rc


def _isolate(rc: RunCollector, *agents: int) -> None:
    for a in agents:
        rc._on_event({"ev": "isolated", "run": 3, "agent": a})


def test_a_run_whose_majority_is_gone_ends_at_once():
    rc = _collector(alive=[0])  # 1 and 2 were killed
    _isolate(rc, 0)
    assert rc._lost_majority()
    assert rc.stop_reason.startswith("lost majority: 0 of 3 members left") and "gone [1, 2]" in rc.stop_reason


def test_everyone_isolated_and_alive_waits_for_a_heal_then_ends():
    rc = _collector(alive=[0, 1, 2])  # a stalled router: every link lapsed, nobody died
    _isolate(rc, 0, 1, 2)
    assert not rc._lost_majority() and rc.stop_reason == ""
    rc.lapse_since -= LAPSE_GRACE_S  # the grace has passed with no heal
    assert rc._lost_majority() and rc.stop_reason.startswith("lost majority")


def test_a_healed_member_is_no_longer_isolated():
    rc = _collector(alive=[0, 1, 2])
    _isolate(rc, 0, 1, 2)
    assert not rc._lost_majority()
    rc._on_event({"ev": "healed", "run": 3, "agent": 1})
    rc.lapse_since = None if rc.lapse_since is None else rc.lapse_since - LAPSE_GRACE_S
    assert not rc._lost_majority()  # 1 runs again: no verdict, however long ago the lapse began
    assert rc.lapse_since is None
    assert rc.isolated == {0, 2}


@pytest.mark.parametrize("done", [[], [2]])
def test_no_verdict_while_a_member_still_runs(done):
    rc = _collector(alive=[0, 1, 2])
    _isolate(rc, 0)
    for a in done:
        rc.done[a] = {"ev": "done", "agent": a}
    assert not rc._lost_majority() and rc.lapse_since is None
