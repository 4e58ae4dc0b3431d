"""Faults on a flying swarm (`dorl swarm fly --faults PLAN`), with real processes — a router, the
world service and 4 drones flying 3 periods: a drone killed mid-episode and back for the next,
the world service killed and restarted mid-episode, a drone frozen past its lease; and the plans
that are refused before anything starts.

Each scenario is a plan file like a user writes; the report says what each fault did, when it
landed, and per period which drones did not fly and why.
"""

from __future__ import annotations

import json

import pytest

from cli_helpers import dorl, processes_mentioning
from dorl_runtime.swarm.faults import FaultPlanError, parse_plan
from dorl_runtime.swarm.fly_faults import check_fly_plan

pytestmark = pytest.mark.timeout(400)
DRONES, PERIODS = 4, 3


def fly(tmp_path, plan: str, method: str = "epos", seeds: int = 2, periods: int = PERIODS, *extra: str) -> dict:
    path = tmp_path / "plan.toml"
    path.write_text(plan)
    proc = dorl("swarm", "fly", "--agents", str(DRONES), "--method", method, "--periods", str(periods),
                "--seeds", str(seeds), "--faults", str(path), "--json", *extra, timeout=380)
    return json.loads(proc.stdout)


def evaluate(method: str, seeds: int) -> dict:
    proc = dorl("evaluate", "--method", method, "--drones", str(DRONES), "--periods", str(PERIODS),
                "--seeds", str(seeds), "--json")
    return json.loads(proc.stdout)


def test_a_greedy_drone_killed_mid_episode_the_survivors_fly_on_and_it_is_back_for_the_next(tmp_path):
    # GIVEN greedy drone 2 killed as period 1 of episode 0 begins, restarted as soon as it may be
    # (greedy drones take nobody back mid-episode: they have no selection run to order it by)
    report = fly(tmp_path, """
        [[fault]]
        action = "kill"
        episode = 0
        at_period = 1
        agents = [2]
        duration_s = 0.0
    """, "greedy")
    [kill] = report["faults"]
    assert kill["applied"] and kill["targets"] == [2]
    assert (kill["landed_episode"], kill["landed_period"]) == (0, 1) and 0 < kill["landed_s"]
    # THEN episode 0 completes with the three survivors: each period closes as soon as they have
    # flown (no timeout), drone 2 is missing from the last periods (greedy drones fly at once: it
    # may have flown period 1 before the kill landed), and the report says why
    first, second = report["episodes"]
    why = "killed by fault #1 (episode 0, period 1)"
    assert first["closed_by"][0] == "all-flew" and first["closed_by"][2] == "survivors-flew"
    assert {t: list(m) for t, m in first["missing"].items()} in ({"1": ["2"], "2": ["2"]}, {"2": ["2"]})
    assert all(m["2"].startswith(why) for m in first["missing"].values())
    assert first["accounts"] == [0, 1, 3] and first["unreported"]["2"].startswith(why)
    assert report["timeouts"] == {}, "the tree was repaired: no selection or observation run timed out"
    # AND its new incarnation started once the episode was over, and flew all of episode 1
    assert kill["restarted_after_episode"] == 0 and "episode start" in kill["note"]
    assert second["closed_by"] == ["all-flew"] * PERIODS and second["missing"] == {}
    assert second["accounts"] == list(range(DRONES))
    assert report["metrics"]["overall"]["mean"] == pytest.approx(
        (first["metrics"]["overall"] + second["metrics"]["overall"]) / 2)


def test_a_drone_killed_mid_episode_is_restarted_and_taken_back_at_a_period(tmp_path):
    # GIVEN drone 2 killed as period 1 of episode 0 begins and restarted at once, and the world
    # frozen for 4 s from period 2 (inside a 10 s lease: nobody sees it gone, the period just
    # waits), so that the new process is up well before the episode ends (a forked drone is up
    # in well under a second)
    report = fly(tmp_path, """
        [[fault]]
        action = "kill"
        episode = 0
        at_period = 1
        agents = [2]
        duration_s = 0.0

        [[fault]]
        action = "freeze"
        episode = 0
        at_period = 2
        agents = ["world"]
        duration_s = 4.0
    """, "epos", 2, 6, "--lease-ms", "10000")
    kill, freeze = report["faults"]
    assert kill["applied"] and freeze["applied"] and "takes it back at a period" in kill["note"]
    first, second = report["episodes"]
    # THEN the survivors took it back at a period of the same episode: the world has it missing
    # from period 1 up to that period and flying from it on, and its account came in
    [(drone, back)] = first["rejoined"].items()
    assert drone == "2" and 2 <= back <= 5, first
    assert sorted(first["missing"]) == [str(t) for t in range(1, back)]
    assert all(list(m) == ["2"] for m in first["missing"].values())
    assert first["accounts"] == list(range(DRONES))
    assert set(report["timeouts"]) <= {"world-silent"}, report["timeouts"]
    # AND the next episode flies all four from its start
    assert second["missing"] == {} and second["accounts"] == list(range(DRONES)) and second["rejoined"] == {}


def test_the_world_restarted_mid_episode_resumes_and_the_metrics_are_the_fault_free_ones(tmp_path):
    # GIVEN the world service killed and started again on its state file as period 1 begins
    report = fly(tmp_path, """
        [[fault]]
        action = "restart"
        episode = 0
        at_period = 1
        agents = ["world"]
    """, seeds=1)
    [restart] = report["faults"]
    assert restart["applied"] and restart["targets"] == ["world"] and restart["landed_period"] == 1
    # THEN the drones asked again while it was down, the period resumed, nobody went missing, and
    # the episode's truth is the fault-free one to the last bit (the world's truth is deterministic)
    [episode] = report["episodes"]
    assert episode["missing"] == {} and episode["closed_by"] == ["all-flew"] * PERIODS
    assert set(report["timeouts"]) <= {"world-silent"}, report["timeouts"]
    assert report["metrics"] == evaluate("epos", 1)["metrics"]


def test_a_drone_frozen_past_its_lease_is_out_like_a_killed_one(tmp_path):
    # GIVEN drone 1 frozen (SIGSTOP) as period 1 of episode 0 begins, for longer than the swarm
    # flies: its 1 s Zenoh lease runs out and the others see it gone
    report = fly(tmp_path, """
        [[fault]]
        action = "freeze"
        episode = 0
        at_period = 1
        agents = [1]
    """)
    first, second = report["episodes"]
    why = "frozen by fault #1 (episode 0, period 1)"
    # THEN episode 0 goes on without it once its lease has run out (the runs repaired)
    assert first["closed_by"] == ["all-flew", "survivors-flew", "survivors-flew"]
    assert first["missing"] == {"1": {"1": why}, "2": {"1": why}}
    assert first["accounts"] == [0, 2, 3] and first["unreported"] == {"1": why}
    # AND episode 1 flies without it from its start, waiting for nobody
    assert second["missing"] == {str(t): {"1": why} for t in range(PERIODS)}
    assert second["closed_by"] == ["survivors-flew"] * PERIODS and second["accounts"] == [0, 2, 3]
    assert report["timeouts"] == {}
    assert report["faults"][0]["undone"] is False  # still frozen when the swarm stopped (and thawed to stop)


# --- plans refused before anything starts ------------------------------------------------------------


@pytest.mark.parametrize(("fault", "says"), [
    ({"action": "kill", "run": 1, "at_period": 1, "agents": [1]}, "run times a `swarm up` fault"),
    ({"action": "kill", "at_iteration": 3, "agents": [1]}, "at_iteration times a `swarm up` fault"),
    ({"action": "kill", "agents": [1]}, "exactly one of at_s or at_period"),
    ({"action": "partition", "at_s": 1, "agents": ["world"]}, "the world service takes kill"),
    ({"action": "kill", "at_period": 1, "agents": ["world"]}, "kill of the world needs duration_s"),
    ({"action": "freeze", "at_s": 1, "agents": ["world"]}, "freeze of the world needs duration_s"),
    ({"action": "kill", "at_s": 1, "agents": ["moon"]}, "\"root\" or \"world\""),
])
@pytest.mark.starts_no_swarm
def test_bad_flying_plans_name_the_fault_and_the_field(fault, says):
    with pytest.raises(FaultPlanError, match=f"fault #1: .*{says}"):
        parse_plan({"fault": [fault]}, list(range(DRONES)), flying=True)


@pytest.mark.starts_no_swarm
def test_swarm_up_plans_refuse_the_flying_fields():
    with pytest.raises(FaultPlanError, match="at_period and episode time a `swarm fly` fault"):
        parse_plan({"fault": [{"action": "kill", "episode": 0, "at_period": 1, "agents": [1]}]}, [0, 1, 2])
    with pytest.raises(FaultPlanError, match="not one of the swarm's ids"):
        parse_plan({"fault": [{"action": "kill", "at_s": 1, "agents": ["world"]}]}, [0, 1, 2])


@pytest.mark.starts_no_swarm
def test_a_flying_plan_is_seeded_and_checked_against_the_episodes_and_periods():
    data = {"seed": 4, "fault": [
        {"action": "kill", "at_period": 1, "random": 2},
        {"action": "restart", "episode": 1, "at_s": 0.5, "agents": ["world"]},
        {"action": "freeze", "episode": 2, "at_period": 0, "agents": [3], "duration_s": 1.5},
    ]}
    plan = parse_plan(data, list(range(8)), flying=True)
    assert plan == parse_plan(data, list(range(8)), flying=True) and len(plan.faults[0].agents) == 2
    kill, world, freeze = plan.faults
    assert (kill.episode, kill.at_period, kill.at_iteration) == (0, 1, None)
    assert world.agents == ("world",) and world.describe() == "restart ['world'] at t=0.5s of episode 1"
    check_fly_plan(plan, episodes=3, periods=2)
    with pytest.raises(FaultPlanError, match=r"fault #3 \(freeze\) is for episode 2, but --seeds 2 flies episodes 0..1"):
        check_fly_plan(plan, episodes=2, periods=2)
    with pytest.raises(FaultPlanError, match=r"fault #1 \(kill\) is due at period 1, but --periods 1 makes periods 0..0"):
        check_fly_plan(plan, episodes=3, periods=1)


@pytest.mark.starts_no_swarm
def test_the_command_line_refuses_a_plan_past_the_flight_before_starting_anything(tmp_path):
    plan = tmp_path / "late.toml"
    plan.write_text('[[fault]]\naction = "kill"\nepisode = 2\nat_period = 0\nagents = [1]\n')
    proc = dorl("swarm", "fly", "--agents", "3", "--method", "greedy", "--seeds", "2", "--faults", str(plan),
                check=False)
    assert proc.returncode == 2 and "fault #1 (kill) is for episode 2, but --seeds 2" in proc.stderr, proc.stderr
    proc = dorl("swarm", "fly", "--method", "greedy", "--faults", str(tmp_path / "none.toml"), check=False)
    assert proc.returncode == 2 and "cannot read fault plan" in proc.stderr
    proc = dorl("swarm", "fly", "--connect", "tcp/127.0.0.1:1", "--swarm", "s", "--faults", str(plan), check=False)
    assert proc.returncode == 2 and "--faults: not for a remote fly" in proc.stderr
    assert not processes_mentioning(str(plan))
