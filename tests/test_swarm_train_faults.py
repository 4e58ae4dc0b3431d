"""Learner faults in a training swarm (`dorl swarm train --faults PLAN`), with real processes — a
router, the world, the learner and 3 learning drones flying 2 periods, 2 episodes per update: the
learner killed mid-episode and restarted, in async mode (the drones fly on, what they sent meanwhile
is lost and counted) and in sync mode (the lost batch is flown again, and the run still learns
exactly what `dorl train` learns); the learner partitioned, its link delayed (namespaces); and the
plans refused before anything starts.
"""

from __future__ import annotations

import csv
import json
import subprocess

import numpy as np
import pytest

from cli_helpers import dorl, processes_mentioning
from dorl_runtime.swarm.faults import FaultPlanError, parse_plan
from dorl_runtime.swarm.fly_faults import check_fly_plan
from dorl_runtime.swarm.netns import netns_supported
from dorl_runtime.swarm.train import check_train_plan

pytestmark = pytest.mark.timeout(400)
DRONES = 3
SCENARIO = ["--periods", "2", "--seed", "0"]
LEARNER = ["--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
           "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1"]
KILL_AT_EPISODE_1 = """
    [[fault]]
    action = "kill"
    episode = 1
    at_period = 1
    agents = ["learner"]
    duration_s = 0.5
"""


def train(tmp_path, out, plan: str, *extra: str) -> dict:
    path = tmp_path / "plan.toml"
    path.write_text(plan)
    proc = dorl("swarm", "train", "--agents", str(DRONES), "--out", str(out), *SCENARIO, *LEARNER, *extra,
                "--faults", str(path), "--json", timeout=380)
    return json.loads(proc.stdout)


def episodes_logged(out) -> list[int]:
    with (out / "train.csv").open() as f:
        return [int(r["episode"]) for r in csv.DictReader(f)]


def check_kill(report: dict) -> None:
    [kill] = report["faults"]
    assert kill["applied"] and kill["targets"] == ["learner"] and kill["undone"]
    assert (kill["landed_episode"], kill["landed_period"]) == (1, 1) and kill["landed_s"] > 0
    [restart] = report["learner_restarts"]
    assert (restart["resumed_version"], restart["resumed_episode"]) == (0, 0), "no update before the kill"
    assert restart["down_s"] >= 0.5 and restart["start_s"] > 0
    assert report["learner_incarnations"] == 2


def test_the_learner_killed_mid_training_async_the_drones_fly_on_and_it_resumes(tmp_path):
    # GIVEN the learner SIGKILLed as period 1 of episode 1 begins, started again 0.5 s later
    out = tmp_path / "run"
    report = train(tmp_path, out, KILL_AT_EPISODE_1, "--async", "--episodes", "6")
    # THEN the run reaches its 6 episodes, the report names the fault and the restart
    assert (report["mode"], report["episodes"], report["updates"]) == ("async", 6, 3)
    check_kill(report)
    # AND the drones flew on meanwhile: what they sent with no learner to take it is counted lost
    tr = report["transitions"]
    assert tr["sent"] == report["episodes_flown"] * DRONES * 2 == report["communication"]["by_kind"][
        "transitions"]["messages"]
    assert tr["received"] + tr["lost"] == tr["sent"]
    assert tr["lost_by_episode"]["1"] >= DRONES, "episode 1's period 1 went out while the learner was dead"
    assert tr["lost"] + tr["lost_with_learner"] >= 2 * DRONES * 2, "episodes 0 and 1 were never learned from"
    assert report["episodes_reflown"] == 0, "async flies on: nothing is flown again"
    assert report["timeouts"] == {} and report["missing"] == 0
    assert episodes_logged(out) == [2, 4, 6] and (out / "policy.npz").is_file()
    assert not processes_mentioning(str(out))


def test_the_learner_killed_mid_training_sync_the_batch_is_flown_again_and_learns_what_dorl_train_learns(tmp_path):
    # GIVEN the same kill in sync mode, and `dorl train` on the same seed
    out = tmp_path / "swarm"
    report = train(tmp_path, out, KILL_AT_EPISODE_1, "--sync", "--episodes", "4")
    dorl("train", "--drones", str(DRONES), "--episodes", "4", "--out", str(tmp_path / "train"), "--no-progress",
         *SCENARIO, *LEARNER)
    check_kill(report)
    # THEN the first batch (episodes 0 and 1) died with the learner and was flown again, with the
    # same seeds under episode numbers 2 and 3, then the second batch as 4 and 5
    assert (report["episodes"], report["updates"], report["episodes_flown"], report["episodes_reflown"]) == (4, 2, 6, 2)
    tr = report["transitions"]
    assert tr["lost"] + tr["lost_with_learner"] == 2 * DRONES * 2 and set(tr["lost_by_episode"]) <= {"0", "1"}
    # AND the run learned exactly what `dorl train` learns: the same policy and logs
    got, want = np.load(out / "policy.npz"), np.load(tmp_path / "train" / "policy.npz")
    assert sorted(got.files) == sorted(want.files)
    assert all(np.array_equal(got[k], want[k]) for k in want.files if k != "__meta__")
    assert str(got["__meta__"]) == str(want["__meta__"])
    assert (out / "eval.csv").read_text() == (tmp_path / "train" / "eval.csv").read_text()
    assert episodes_logged(out) == episodes_logged(tmp_path / "train") == [2, 4]
    assert report["learner"]["masked"] == 0, "no half-flown episode reached the new incarnation"
    assert not processes_mentioning(str(out))


def own_namespaces() -> set[str]:
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split("\n")
    return {line.split()[0] for line in listed if line.startswith("dr")}


@pytest.mark.skipif(not netns_supported(), reason="needs root and `ip netns` (network namespaces)")
def test_the_learner_partitioned_with_its_link_delayed_the_run_completes(tmp_path):
    # GIVEN the learner on its own namespace, its link delayed 30 ms from the start, and cut for
    # 2 s (past the 1 s Zenoh lease) as period 1 of episode 1 begins
    before = own_namespaces()
    out = tmp_path / "run"
    report = train(tmp_path, out, """
        [[fault]]
        action = "delay"
        episode = 0
        at_period = 0
        agents = ["learner"]
        delay_ms = 30

        [[fault]]
        action = "partition"
        episode = 1
        at_period = 1
        agents = ["learner"]
        duration_s = 2.0
    """, "--async", "--episodes", "6")
    delay, cut = report["faults"]
    assert delay["applied"] and delay["method"] in ("netem", "relay") and delay["targets"] == ["learner"]
    assert cut["applied"] and cut["method"] == "link-down" and cut["undone"], "healed after 2 s"
    # THEN training completes: the learner was never killed, what crossed no link is counted lost
    assert (report["episodes"], report["updates"], report["learner_restarts"]) == (6, 3, [])
    tr = report["transitions"]
    assert tr["lost_by_episode"]["1"] >= DRONES and tr["received"] + tr["lost"] == tr["sent"]
    assert tr["lost_with_learner"] == 0
    assert report["communication"]["wire_bytes"]["source"] == "veth", "the learner's link is measured too"
    assert episodes_logged(out) == [2, 4, 6]
    assert not processes_mentioning(str(out))
    assert own_namespaces() <= before, "the learner's namespace is gone with the drones'"


@pytest.mark.parametrize(("fault", "message"), [
    ({"action": "kill", "at_period": 0, "agents": ["learner"]}, "needs duration_s"),
    ({"action": "freeze", "at_period": 0, "agents": ["learner"]}, "needs duration_s"),
    ({"action": "kill", "at_period": 0, "episode": 4, "agents": ["learner"], "duration_s": 1}, "--episodes 4"),
])
def test_learner_plans_that_could_not_complete_are_refused(fault, message):
    with pytest.raises(FaultPlanError, match=message):
        check_train_plan(parse_plan({"fault": [fault]}, list(range(DRONES)), flying=True), 4, 2)


def test_a_flying_swarm_refuses_a_learner_fault():
    plan = parse_plan({"fault": [{"action": "restart", "at_period": 0, "agents": ["learner"]}]},
                      list(range(DRONES)), flying=True)
    with pytest.raises(FaultPlanError, match="no learner"):
        check_fly_plan(plan, 2, 2)


def test_swarm_train_refuses_a_bad_plan_before_starting(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\naction = "kill"\nat_period = 0\nagents = ["learner"]\n')
    proc = dorl("swarm", "train", "--agents", "3", "--out", str(tmp_path / "run"), "--faults", str(plan),
                check=False)
    assert proc.returncode == 2 and "needs duration_s" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists() and not processes_mentioning(str(tmp_path))
