"""Learner faults in a training swarm (`dorl swarm train --faults PLAN`), with real processes — a
router, the world, the learner and 3 learning drones flying 2 periods, 2 episodes per update: the
learner killed mid-episode and restarted, in async mode (the drones fly on, what they sent meanwhile
is lost and counted) and in sync mode (the lost batch is flown again, and the run still learns
exactly what `dorl train` learns); the learner partitioned, its link delayed (namespaces); and the
plans refused before anything starts. Then the rest of the swarm failing while it trains: a drone
killed mid-episode (its steps masked and counted per drone, in both modes; sync learns from the
masked episode), the world restarted mid-episode (sync still learns what `dorl train` learns), the
learner's link lossy and delayed (everything sent is received or counted lost), hostile transitions
against a running learner; and, in memory, the learner's side of these: the world's report of who
did not fly closing an episode, and weights put again when nothing comes in after an update.
"""

from __future__ import annotations

import csv
import json
import subprocess

import numpy as np
import pytest

from cli_helpers import dorl, processes_mentioning
from dorl_runtime.coordinator.trainer import TIMING_COLUMNS
from dorl_runtime.swarm.faults import FaultPlanError, parse_plan
from dorl_runtime.swarm.fly_faults import check_fly_plan
from dorl_runtime.swarm.netns import netns_supported
from dorl_runtime.swarm.train import check_train_plan

pytestmark = pytest.mark.timeout(400)
DRONES = 3
from conftest import REFERENCE_LEARNER as LEARNER, REFERENCE_SCENARIO as SCENARIO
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


def untimed_rows(path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(f)]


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


def test_the_learner_killed_mid_training_sync_the_batch_is_flown_again_and_learns_what_dorl_train_learns(tmp_path, dorl_train_reference):
    # GIVEN the same kill in sync mode, and `dorl train` on the same seed
    out = tmp_path / "swarm"
    report = train(tmp_path, out, KILL_AT_EPISODE_1, "--sync", "--episodes", "4")
    train_dir = dorl_train_reference
    check_kill(report)
    # THEN the first batch (episodes 0 and 1) died with the learner and was flown again, with the
    # same seeds under episode numbers 2 and 3, then the second batch as 4 and 5
    assert (report["episodes"], report["updates"], report["episodes_flown"], report["episodes_reflown"]) == (4, 2, 6, 2)
    tr = report["transitions"]
    assert tr["lost"] + tr["lost_with_learner"] == 2 * DRONES * 2 and set(tr["lost_by_episode"]) <= {"0", "1"}
    # AND the run learned exactly what `dorl train` learns: the same policy and logs
    got, want = np.load(out / "policy.npz"), np.load(train_dir / "policy.npz")
    assert sorted(got.files) == sorted(want.files)
    assert all(np.array_equal(got[k], want[k]) for k in want.files if k != "__meta__")
    assert str(got["__meta__"]) == str(want["__meta__"])
    assert (out / "eval.csv").read_text() == (train_dir / "eval.csv").read_text()
    assert episodes_logged(out) == episodes_logged(train_dir) == [2, 4]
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
@pytest.mark.starts_no_swarm
def test_learner_plans_that_could_not_complete_are_refused(fault, message):
    with pytest.raises(FaultPlanError, match=message):
        check_train_plan(parse_plan({"fault": [fault]}, list(range(DRONES)), flying=True), 4, 2)


@pytest.mark.starts_no_swarm
def test_a_flying_swarm_refuses_a_learner_fault():
    plan = parse_plan({"fault": [{"action": "restart", "at_period": 0, "agents": ["learner"]}]},
                      list(range(DRONES)), flying=True)
    with pytest.raises(FaultPlanError, match="no learner"):
        check_fly_plan(plan, 2, 2)


@pytest.mark.starts_no_swarm
def test_swarm_train_refuses_a_bad_plan_before_starting(tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text('[[fault]]\naction = "kill"\nat_period = 0\nagents = ["learner"]\n')
    proc = dorl("swarm", "train", "--agents", "3", "--out", str(tmp_path / "run"), "--faults", str(plan),
                check=False)
    assert proc.returncode == 2 and "needs duration_s" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "run").exists() and not processes_mentioning(str(tmp_path))


# --- drones, the world and the transitions' links ---------------------------------------------------

KILL_DRONE_2 = """
    [[fault]]
    action = "kill"
    episode = 1
    at_period = 1
    agents = [2]
"""


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_drone_killed_mid_training_its_steps_are_masked_and_training_goes_on(tmp_path, mode):
    # GIVEN drone 2 SIGKILLed for good as period 1 of episode 1 begins (the survivors, 2 of 3, keep
    # their majority)
    out = tmp_path / "run"
    report = train(tmp_path, out, KILL_DRONE_2, f"--{mode}", "--episodes", "4")
    [kill] = report["faults"]
    assert kill["applied"] and kill["targets"] == [2] and (kill["landed_episode"], kill["landed_period"]) == (1, 1)
    # THEN the run reaches its 4 episodes and 2 updates; in sync mode nothing is flown again: the
    # episodes with a dead drone are learned from, its steps masked
    assert (report["episodes"], report["updates"]) == (4, 2)
    if mode == "sync":
        assert (report["episodes_flown"], report["episodes_reflown"]) == (4, 0)
    # AND the learner masked drone 2's steps only: those the world says it never flew (period 1 of
    # episode 1, every period of episodes 2 and 3 in sync), and at most its period 0 of episode 1,
    # flown but killed before the transition went out
    masks = report["masks"]
    assert set(masks["masked_by_drone"]) == {"2"}, masks
    masked = masks["masked_by_drone"]["2"]
    assert masked == report["learner"]["masked"] and masks["did_not_fly"] <= masked <= masks["did_not_fly"] + 1
    if mode == "sync":
        assert masks["did_not_fly"] == 1 + 2 * 2
        assert sum(masks["closed_by"].values()) == 4 and set(masks["closed_by"]) <= {"complete", "world-grace"}
        waits = report["sync_waits"]
        assert [w["episodes"] for w in waits] == [[0, 1], [2, 3]] and sum(w["masked"] for w in waits) == masked
        # episode 1 waited out the grace after the world's report only if drone 2 died before its
        # period-0 transition went out; episodes 2 and 3 close at once: the world says it flew neither
        assert waits[0]["closed_short"] in ({}, {"1": "world-grace"}) and waits[1]["closed_short"] == {}
    # AND the report names the drone and why, period by period
    first = next(e for e in report["episodes_missing"] if e["episode"] == 1)
    assert "killed by fault #1" in first["missing"]["1"]["2"] and "2" in first["unreported"]
    assert all("2" in e["unreported"] for e in report["episodes_missing"]), "killed for good"
    tr = report["transitions"]
    assert tr["lost"] == 0 and tr["settled"] == "all received", tr
    # drone 2's period 0 of episode 1, if it went out before the kill: received, never reported sent
    unreported = sum(tr["received_unreported"].values())
    assert set(tr["received_unreported"]) <= {"1"} and unreported <= 1
    if mode == "sync":
        assert masked + unreported == 6, "drone 2 held 8 steps of episodes 0..3 and sent 2 + unreported"
    assert episodes_logged(out) == [2, 4] and (out / "policy.npz").is_file()
    assert not processes_mentioning(str(out))


def test_the_world_restarted_mid_training_the_period_resumes_and_sync_still_learns_what_dorl_train_learns(tmp_path, dorl_train_reference):
    # GIVEN the world service killed and started again on its state file as period 1 of episode 1
    # begins, in sync mode, and `dorl train` on the same seed
    out = tmp_path / "swarm"
    report = train(tmp_path, out, """
        [[fault]]
        action = "restart"
        episode = 1
        at_period = 1
        agents = ["world"]
    """, "--sync", "--episodes", "4")
    train_dir = dorl_train_reference
    [restart] = report["faults"]
    assert restart["applied"] and restart["targets"] == ["world"] and restart["landed_episode"] == 1
    # THEN the drones waited for it (their sensing query asked again, bounded), the period resumed
    # and every episode was flown once, by every drone, with nothing lost or masked
    assert set(report["timeouts"]) <= {"world-silent"}, report["timeouts"]
    assert (report["episodes"], report["updates"], report["episodes_flown"], report["episodes_reflown"]) == (4, 2, 4, 0)
    assert report["missing"] == 0 and report["episodes_missing"] == []
    assert report["masks"]["masked_by_drone"] == {} and report["learner"]["masked"] == 0
    tr = report["transitions"]
    assert tr["sent"] == tr["received"] == 4 * DRONES * 2 and tr["lost"] == 0
    # AND the resumed world's truth is the fault-free one: the run learned exactly what `dorl train` learns
    got, want = np.load(out / "policy.npz"), np.load(train_dir / "policy.npz")
    assert all(np.array_equal(got[k], want[k]) for k in want.files if k != "__meta__")
    assert (out / "eval.csv").read_text() == (train_dir / "eval.csv").read_text()
    assert untimed_rows(out / "train.csv") == untimed_rows(train_dir / "train.csv"), \
        "the world's metrics of every episode too"
    assert not processes_mentioning(str(out))


LOSSY_LEARNER_LINK = """
    [[fault]]
    action = "delay"
    episode = 0
    at_period = 0
    agents = ["learner"]
    delay_ms = 30

    [[fault]]
    action = "loss"
    episode = 0
    at_period = 0
    agents = ["learner"]
    loss_pct = 30
"""


@pytest.mark.skipif(not netns_supported(), reason="needs root and `ip netns` (network namespaces)")
@pytest.mark.parametrize(("mode", "episodes"), [("async", 6), ("sync", 4)])
def test_the_learners_link_lossy_and_delayed_what_is_lost_is_counted_and_the_run_completes(tmp_path, mode, episodes):
    # GIVEN the learner on its own namespace, its link delayed 30 ms and dropping 30 % of its
    # frames (both ways) from the first period on
    before = own_namespaces()
    out = tmp_path / "run"
    report = train(tmp_path, out, LOSSY_LEARNER_LINK, f"--{mode}", "--episodes", str(episodes))
    delay, loss = report["faults"]
    assert delay["applied"] and loss["applied"] and not loss["undone"], report["faults"]
    assert delay["targets"] == loss["targets"] == ["learner"]
    # THEN the run completes; every transition is accounted: received by the learner or lost,
    # settled on a learner report made after the last update (the report says which)
    assert (report["episodes"], report["updates"]) == (episodes, episodes // 2)
    tr = report["transitions"]
    assert tr["sent"] == report["communication"]["by_kind"]["transitions"]["messages"] == \
        report["episodes_flown"] * DRONES * 2
    assert tr["received"] + tr["lost"] == tr["sent"] and tr["received_unreported"] == {}, tr
    assert tr["lost"] == sum(tr["lost_by_episode"].values())
    assert tr["settled"] in ("all received", "a learner report after the last update"), tr["settled"]
    # AND in sync mode every batch's wait for its version ended, and says why when an episode was
    # closed short of a step (flown steps missing a while after the world's report: lost)
    if mode == "sync":
        assert [w["episodes"] for w in report["sync_waits"]] == [[0, 1], [2, 3]]
        for w in report["sync_waits"]:
            assert set(w["closed_short"].values()) <= {"world-grace", "moved-on", "timeout"}
            assert (w["masked"] > 0) == bool(w["closed_short"]), w
        assert report["episodes_reflown"] == 0
    assert report["learner_restarts"] == [] and report["missing"] == 0
    assert episodes_logged(out) == list(range(2, episodes + 1, 2))
    assert not processes_mentioning(str(out))
    assert own_namespaces() <= before


@pytest.mark.timeout(180)
def test_hostile_transitions_against_a_running_async_learner_are_refused_and_counted(tmp_path):
    # test_learner_service.py covers, against a real `dorl learner`, a transition on another drone's
    # key, a NaN observation, a version never published and garbage; here the rest, in async mode:
    # wrong shapes, a drone id outside the swarm, a NaN reward, an action out of range, and
    # transitions acting with weights older than max_staleness allows
    from test_learner_service import SWARM, Client, transition_payload

    from dorl_runtime.agent.learning_protocol import Transition
    from dorl_runtime.env.vecenv import episode_seed
    from dorl_runtime.swarm.children import Children, dorl_command
    from dorl_runtime.swarm.processes import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run"
    D = 199
    seeds = [episode_seed(4, k) for k in range(4)]

    def episode(e: int, version: int) -> list[Transition]:
        return [Transition(e, seeds[e], t, u, version, np.full(D, 0.1 * u, dtype=np.float32), (t + u) % 9, -0.5 * t,
                           t == 1) for t in range(2) for u in range(DRONES)]

    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        client = Client(endpoint)
        try:
            kids.spawn("learner", dorl_command(
                "learner", "--swarm", SWARM, "--connect", endpoint, "--drones", str(DRONES), "--periods", "2",
                "--episodes", "3", "--seed", "4", "--async", "--out", str(out), "--set", "learner.envs=1",
                "--set", "learner.workers=0", "--set", "learner.eval_interval=0", "--set", "learner.hidden=8",
                "--set", "learner.epochs=1", "--set", "learner.max_staleness=0", "--no-tensorboard"))
            assert client.report("weights")["version"] == 0, (tmp_path / "learner.log").read_text()
            # GIVEN version 1, learned from episode 0
            for t in episode(0, 0):
                client.send(*transition_payload(t))
            report = client.report("weights")
            while report["version"] < 1:
                report = client.report("weights")
            # WHEN hostile transitions arrive at the running learner
            good = episode(1, 1)
            client.send(*transition_payload(Transition(1, seeds[1], 0, 0, 1, np.zeros(D + 5, dtype=np.float32), 1,
                                                       0.0, False)))  # wrong shape
            client.send(*transition_payload(Transition(1, seeds[1], 0, 7, 1, good[0].obs, 1, 0.0, False)))  # drone 7
            client.send(*transition_payload(Transition(1, seeds[1], 0, 1, 1, good[1].obs, 1, float("nan"), False)))
            client.send(*transition_payload(Transition(1, seeds[1], 0, 2, 1, good[2].obs, 9, 0.0, False)))  # action 9
            for t in good:
                client.send(*transition_payload(t))
            # (a drone's later episode would tell the learner its earlier one is over: these come after)
            for t in episode(2, 0):  # acted with version 0: max_staleness 0 keeps the newest only
                client.send(*transition_payload(t))
            report = client.report("weights")
            while report["version"] < 2:
                report = client.report("weights")
            for t in episode(3, 2):
                client.send(*transition_payload(t))
            # THEN it refuses and counts each, drops the stale episode whole, and learns on from the good ones
            done = client.report("done")
            assert done["version"] == 3 and done["episode"] == 3
            assert done["refused"] == {"bad-shape": 1, "unknown-sender": 1, "nan": 1, "bad-body": 1}, done["refused"]
            assert (done["stale"], done["episodes_empty"], done["masked"]) == (2 * DRONES, 1, 0)
            assert [p[0] for p in done["received"]] == [0, 1, 2, 3], "every well-formed one is counted received"
        finally:
            client.close()
    assert episodes_logged(out) == [1, 2, 3]


# --- the learner's side, in memory ------------------------------------------------------------------


@pytest.mark.starts_no_swarm
def test_the_worlds_report_of_who_did_not_fly_closes_an_episode_and_names_the_masked_drone():
    from dorl_runtime.agent.learning_protocol import Transition
    from dorl_runtime.learner.assembly import EpisodeAssembler, SwarmShape

    def tr(e: int, t: int, d: int) -> Transition:
        return Transition(e, 5, t, d, 0, np.zeros(4, dtype=np.float32), 1, 0.0, t == 1)

    a = EpisodeAssembler(SwarmShape(3, 2, 4), "sync", world_metrics=True, world_grace_s=5.0)
    # GIVEN drone 2 dead from period 1 of episode 0 on, its period-0 transition lost with it, and
    # the world's report of episode 1 in before any transition of it
    a.on_world_episode({"episode": 1, "metrics": {}, "missing": {"0": [2], "1": [2]}}, now=0.0)
    for e in (0, 1):
        for t in (0, 1):
            for d in (0, 1):
                a.add(str(d), tr(e, t, d), 0.0, next_batch=2)
    a.on_world_episode({"episode": 0, "metrics": {}, "missing": {"1": [2], "9": [2], "0": [7, "x"]}}, now=1.0)
    # THEN episode 1 is complete at once (the world says drone 2 flew none of it), while episode 0
    # waits the grace for the step drone 2 flew; sync keeps episode order, so nothing is batched yet
    assert a.take_batch(2, 5.9) is None and a.closed_by == {"complete": 1}
    b = a.take_batch(2, 6.0)
    assert b.episodes == (0, 1) and b.closed_by == ("world-grace", "complete")
    assert b.masked == 4 and b.masked_by_drone == {2: 4} and a.counts["did-not-fly"] == 3
    assert b.mask[:, :, 2].tolist() == [[0.0, 0.0], [0.0, 0.0]] and b.mask[:, :, :2].all()


@pytest.mark.starts_no_swarm
def test_the_learner_puts_its_newest_weights_again_when_nothing_comes_in_after_an_update(tmp_path):
    from test_learner_service import CFG, KEYS, LEARN, SWARM, V, transition_payload

    from dorl_runtime.agent.envelope import open_envelope
    from dorl_runtime.agent.learning_protocol import MAX_WEIGHTS_PAYLOAD, Transition, Weights
    from dorl_runtime.learner.service import REPUBLISH_TICKS, LearnerService, build_learner_trainer
    from dorl_runtime.methods.selectors import NamedSelector

    trainer = build_learner_trainer(CFG, LEARN.model_copy(update={"eval_interval": 0, "episodes": 4}), V,
                                    NamedSelector.of("epos"), tmp_path, tensorboard=False)
    puts: list[str] = []
    svc = LearnerService(trainer, KEYS, 1, lambda k, p: puts.append(k), mode="sync")
    D = trainer.env.obs_dim

    def weights_puts() -> int:
        return puts.count(KEYS.learn_weights)

    try:
        svc.start()
        for _ in range(2 * REPUBLISH_TICKS):
            svc.on_tick()
        assert weights_puts() == 1, "version 0 is fetched from learn/latest: never put again"
        for e in range(2):
            for t in range(2):
                for u in range(3):
                    svc.on_transition(*transition_payload(Transition(e, 5 + e, t, u, 0, np.zeros(D, dtype=np.float32),
                                                                     1, 0.0, t == 1)), now=0.0)
        svc.published(svc.learn(svc.ready_batch(0.0)))
        assert weights_puts() == 2
        # WHEN nothing comes in after version 1 went out (its put lost on the way, say)
        for _ in range(REPUBLISH_TICKS - 1):
            svc.on_tick()
        assert weights_puts() == 2
        svc.on_tick()
        # THEN it goes out again, and the counts say so; a transition since stops it
        assert weights_puts() == 3 and svc.counts()["republished"] == 1
        assert Weights.from_body(open_envelope(svc.latest, SWARM, MAX_WEIGHTS_PAYLOAD).body).version == 1
        svc.on_transition(*transition_payload(Transition(2, 7, 0, 0, 1, np.zeros(D, dtype=np.float32), 1, 0.0,
                                                         False)), now=0.0)
        for _ in range(2 * REPUBLISH_TICKS):
            svc.on_tick()
        assert weights_puts() == 3
    finally:
        trainer.close()


@pytest.mark.starts_no_swarm
def test_a_done_learner_owes_a_report_as_soon_as_late_transitions_come_in(tmp_path):
    from test_learner_service import CFG, KEYS, LEARN, transition_payload, V

    from dorl_runtime.agent.envelope import open_envelope, unpack_map
    from dorl_runtime.agent.learning_protocol import Transition
    from dorl_runtime.learner.service import LearnerService, build_learner_trainer
    from dorl_runtime.methods.selectors import NamedSelector

    trainer = build_learner_trainer(CFG, LEARN.model_copy(update={"eval_interval": 0, "episodes": 2}), V,
                                    NamedSelector.of("epos"), tmp_path, tensorboard=False)
    reports: list[dict] = []
    svc = LearnerService(trainer, KEYS, 1, lambda k, p: reports.append(unpack_map(open_envelope(p, "ltest").body, {}))
                         if k == KEYS.learn_report else None, mode="sync")
    D = trainer.env.obs_dim

    def send(e: int, t: int, u: int) -> None:
        svc.on_transition(*transition_payload(Transition(e, 5 + e, t, u, 0, np.zeros(D, dtype=np.float32), 1, 0.0,
                                                         t == 1)), now=0.0)

    try:
        svc.start()
        for e in range(2):
            for t in range(2):
                for u in range(3):
                    send(e, t, u)
        assert not svc.owes_report, "not done yet: the counts go out on the tick"
        # the last update, on its thread (the driver marks it busy): the trainer's counters move
        # on before the weights go out, and a report made meanwhile still says version 0, episode 0
        batch = svc.ready_batch(0.0)
        svc.busy = True
        update = svc.learn(batch)
        send(2, 0, 0)
        assert svc.done and not svc.owes_report, "no late counts while the update runs"
        svc.on_tick()
        assert (reports[-1]["version"], reports[-1]["episode"]) == (0, 0), reports[-1]
        svc.busy = False
        svc.published(update)
        assert (reports[-1]["ev"], reports[-2]["version"], reports[-2]["episode"]) == ("done", 1, 2)
        assert svc.done and not svc.owes_report, "the last update's report carried every count"
        # WHEN a transition of an episode flown past the end comes in
        send(2, 0, 1)
        # THEN a report is owed, and flushing it sends the count once
        assert svc.owes_report
        n = len(reports)
        svc.flush_received()
        assert len(reports) == n + 1 and [2, 2] in reports[-1]["received"]
        assert not svc.owes_report
        svc.flush_received()
        assert len(reports) == n + 1, "nothing new: nothing sent"
    finally:
        trainer.close()
