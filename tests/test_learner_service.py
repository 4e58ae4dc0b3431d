"""The learner service: a rollout replayed from transitions is bit for bit the one `dorl train`
collects; the buffer closes, masks and batches episodes as documented; the service in memory makes
`dorl train`'s very update; and `dorl learner` as a real process behind a real Zenoh router counts
hostile transitions, learns from a valid episode and serves its newest weights."""

from __future__ import annotations

import csv
import queue
import signal
import subprocess
import threading

import numpy as np
import pytest

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning_protocol import LEARNER_SENDER, MAX_WEIGHTS_PAYLOAD, Transition, Weights
from dorl_runtime.agent.world_protocol import WORLD_SENDER
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.config import apply_overrides, build_config
from dorl_runtime.coordinator.do_rl_trainer import build_do_rl_trainer
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.replay import ReplayError, replay_rollout
from dorl_runtime.coordinator.rollout import collect
from dorl_runtime.coordinator.trainer import TIMING_COLUMNS
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.vecenv import WorldVecEnv, episode_seed
from dorl_runtime.learner.assembly import EpisodeAssembler, SwarmShape
from dorl_runtime.learner.service import LearnerService, SwarmEpisodes, build_learner_trainer
from dorl_runtime.methods.selectors import NamedSelector
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port

CFG = apply_overrides(build_config({}), ["drones=3", "periods=2"])
V = load_testbed("dense").values
LEARN = LearnerConfig(episodes=2, envs=2, workers=0, eval_interval=2, eval_episodes=2, hidden=8, epochs=1)
SEEDS = [episode_seed(LEARN.seed, k) for k in range(2)]
SWARM = "ltest"
KEYS = Keys(SWARM)


def transition_payload(tr: Transition, sender: str | None = None, kind: Kind = Kind.LEARN) -> tuple[str, bytes]:
    sender = str(tr.drone) if sender is None else sender
    env = Envelope(SWARM, kind, sender, 1, tr.episode, 0, "", tr.t, tr.to_body())
    return KEYS.learn_transition(sender), env.encode()


def transitions_of(ro, seeds, version: int = 0, first: int = 0):
    """What the drones of an in-process rollout would have sent, episode by episode."""
    T, E, U = ro.actions.shape
    for e in range(E):
        for t in range(T):
            for u in range(U):
                yield Transition(first + e, seeds[e], t, u, version, ro.obs[t, e, u], int(ro.actions[t, e, u]),
                                 float(ro.rewards[t, e, u]), t == T - 1)


def world_report(episode: int, info: dict) -> bytes:
    body = {"ev": "episode", "episode": episode, "metrics": info["episode"], "start": info["start"]}
    return Envelope(SWARM, Kind.REPORT, WORLD_SENDER, 1, episode, 0, "", -1, pack_map(body)).encode()


# --- replay -------------------------------------------------------------------------------------


def test_a_replayed_rollout_is_the_collected_one_bit_for_bit():
    env = WorldVecEnv(CFG.model_copy(update={"split": "train"}), V, 2, NamedSelector.of("auto"))
    trainer = build_learner_trainer(CFG, LEARN.model_copy(update={"eval_interval": 0}), V, NamedSelector.of("epos"),
                                    None, tensorboard=False)
    actor, critic = trainer.learner.actor, trainer.learner.critic
    ro = collect(env, actor, critic, SEEDS, sample=True)
    back = replay_rollout(actor, critic, ro.obs, ro.actions, ro.rewards, ro.dones, None, ro.episodes)
    for name in ("obs", "actions", "logp", "values", "rewards", "dones", "actor_h", "critic_h"):
        a, b = getattr(ro, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.mask is None and back.episodes == ro.episodes
    with pytest.raises(ReplayError, match="actions"):
        replay_rollout(actor, critic, ro.obs, ro.actions[:1], ro.rewards, ro.dones)


def test_the_learner_describes_the_episodes_as_dorl_train_does():
    env = WorldVecEnv(CFG.model_copy(update={"split": "train"}), V, 2, NamedSelector.of("auto"))
    assert SwarmEpisodes(CFG, 2).describe() == env.describe(), "checkpoints of either resume in the other"
    with pytest.raises(RuntimeError, match="replays"):
        SwarmEpisodes(CFG, 2).reset([0])


# --- the buffer ---------------------------------------------------------------------------------

SHAPE = SwarmShape(drones=2, periods=2, obs_dim=3)


def tr(episode: int, t: int, drone: int, version: int = 0, seed: int = 5) -> Transition:
    return Transition(episode, seed, t, drone, version, np.full(3, t + drone, dtype=np.float32), 1, 0.5, t == 1)


def fill(a: EpisodeAssembler, episode: int, drones=(0, 1), periods=(0, 1), version: int = 0, now: float = 0.0):
    for t in periods:
        for d in drones:
            a.add(str(d), tr(episode, t, d, version), now)


def test_a_drone_that_moved_on_leaves_its_missing_steps_masked():
    a = EpisodeAssembler(SHAPE, "sync")
    fill(a, 0, drones=(0,))
    a.add("1", tr(0, 0, 1), 0.0)  # drone 1 never sends its last period of episode 0 ...
    assert a.take_batch(1, 0.0) is None
    a.add("1", tr(1, 0, 1), 0.0)  # ... and moves on: episode 0 is over
    b = a.take_batch(1, 0.0)
    assert b.episodes == (0,) and b.masked == 1 and a.counts["masked"] == 1
    assert b.mask[:, 0].tolist() == [[1.0, 1.0], [1.0, 0.0]]
    assert b.obs[1, 0, 1].tolist() == [0, 0, 0] and b.rewards[1, 0, 1] == 0 and b.dones[:, 0].tolist() == [False, True]


def test_a_silent_drone_closes_its_episode_after_the_timeout():
    a = EpisodeAssembler(SHAPE, "async", close_after_s=5.0)
    fill(a, 0, drones=(0,), now=10.0)
    assert a.take_batch(1, 14.9) is None
    b = a.take_batch(1, 15.0)
    assert b.masked == 2 and b.mask[:, 0, 1].tolist() == [0.0, 0.0]


def test_sync_batches_in_episode_order_and_async_does_not_wait():
    for mode, want in (("sync", None), ("async", (1,))):
        a = EpisodeAssembler(SHAPE, mode, world_metrics=True)
        fill(a, 0)
        fill(a, 1)
        a.on_world_episode({"episode": 1, "metrics": {"overall": 0.5}, "start": 3})  # episode 0's is not in yet
        got = a.take_batch(1, 0.0)
        assert (got.episodes if got else None) == want, mode
        if mode == "async":
            assert got.infos == [{"episode": {"overall": 0.5}, "start": 3}]
    a = EpisodeAssembler(SHAPE, "sync")
    fill(a, 1)
    fill(a, 0)
    b = a.take_batch(2, 0.0)
    assert b.episodes == (0, 1) and b.mask is None and b.versions == (0, 0)
    with pytest.raises(EnvelopeRejected):
        a.add("0", tr(0, 0, 0), 0.0)
    assert a.counts["late"] == 1


def test_async_drops_transitions_older_than_max_staleness():
    a = EpisodeAssembler(SHAPE, "async", max_staleness=2, version=5)
    fill(a, 0, drones=(0,), version=2)  # 3 versions behind: dropped as they arrive
    fill(a, 0, drones=(1,), version=3)
    assert a.counts["stale"] == 2
    a.version = 6  # an update while the episode filled: version 3 is now too old as well
    assert a.take_batch(1, 0.0) is None and a.counts["episodes-empty"] == 1 and a.counts["stale"] == 4
    fill(a, 1, version=4)
    b = a.take_batch(1, 0.0)
    assert b.episodes == (1,) and b.mask is None
    sync = EpisodeAssembler(SHAPE, "sync", max_staleness=0, version=5)
    fill(sync, 0, version=1)
    assert sync.take_batch(1, 0.0).mask is None, "sync keeps every version: the orchestrator waits for each"


@pytest.mark.parametrize("make, reason", [
    (lambda: ("1", tr(0, 0, 0)), "unknown-sender"),
    (lambda: ("7", tr(0, 0, 7)), "unknown-sender"),
    (lambda: ("0", Transition(0, 5, 0, 0, 0, np.zeros(4, dtype=np.float32), 1, 0.0, False)), "bad-shape"),
    (lambda: ("0", tr(0, 2, 0)), "bad-step"),
    (lambda: ("0", Transition(0, 5, 0, 0, 0, np.zeros(3, dtype=np.float32), 1, 0.0, True)), "bad-done"),
    (lambda: ("0", tr(0, 0, 0, version=1)), "future-version"),
    (lambda: ("1", tr(0, 0, 1, seed=6)), "seed-mismatch"),
    (lambda: ("0", tr(0, 0, 0)), "duplicate"),
], ids=lambda x: x if isinstance(x, str) else "")
def test_hostile_transitions_are_refused_and_counted(make, reason):
    a = EpisodeAssembler(SHAPE, "async")
    a.add("0", tr(0, 0, 0), 0.0)
    sender, bad = make()
    with pytest.raises(EnvelopeRejected) as err:
        a.add(sender, bad, 0.0)
    assert err.value.reason == reason and a.counts[reason] == 1


def test_the_buffer_stays_under_its_bound_but_admits_the_next_sync_batch():
    one = SHAPE.episode_bytes()
    a = EpisodeAssembler(SHAPE, "async", max_bytes=one)
    a.add("0", tr(0, 0, 0), 0.0)
    with pytest.raises(EnvelopeRejected):
        a.add("0", tr(1, 0, 0), 0.0)
    assert a.counts["buffer-full"] == 1 and a.buffered_bytes() == one
    s = EpisodeAssembler(SHAPE, "sync", max_bytes=0)
    s.add("0", tr(0, 0, 0), 0.0, next_batch=2)
    s.add("0", tr(1, 0, 0), 0.0, next_batch=2)
    with pytest.raises(EnvelopeRejected):
        s.add("0", tr(2, 0, 0), 0.0, next_batch=2)


# --- the service in memory ------------------------------------------------------------------------


def rows(path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(f)]


def test_the_service_makes_the_update_dorl_train_makes(tmp_path):
    # GIVEN `dorl train`'s trainer and a learner's, from the same settings
    ref = build_do_rl_trainer(CFG, LEARN, V, NamedSelector.of("auto"), tmp_path / "train", tensorboard=False)
    mine = build_learner_trainer(CFG, LEARN, V, NamedSelector.of("epos"), tmp_path / "learner", tensorboard=False)
    puts: list[tuple[str, bytes]] = []
    svc = LearnerService(mine, KEYS, 1, lambda k, p: puts.append((k, p)), mode="sync", world_metrics=True)
    try:
        svc.start()
        assert [k for k, _ in puts] == [KEYS.learn_weights, KEYS.learn_report]
        assert Weights.from_body(open_envelope(svc.latest, SWARM, MAX_WEIGHTS_PAYLOAD).body).version == 0
        # the episodes the swarm's drones fly with version 0 are the ones `dorl train` collects
        ro = collect(ref.env, mine.learner.actor, mine.learner.critic, SEEDS, sample=True)
        ref.train()
        # WHEN the drones' transitions and the world's reports come in
        sent = list(transitions_of(ro, SEEDS))
        for i, t in enumerate(sent):
            svc.on_transition(*transition_payload(t), now=0.0)
            assert i == len(sent) - 1 or svc.ready_batch(0.0) is None, "sync waits for whole episodes"
        assert svc.ready_batch(0.0) is None, "and for the world's reports"
        for e, info in enumerate(ro.episodes):
            svc.on_world_report(world_report(e, info))
        batch = svc.ready_batch(0.0)
        svc.busy = True
        update = svc.learn(batch)
        svc.busy = False
        svc.published(update)
    finally:
        ref.close()
        mine.close()
    # THEN the same policy, the same training and evaluation logs, and version 1 published
    want, got = ref.policy(), mine.policy()
    assert sorted(want.arrays) == sorted(got.arrays)
    assert all(np.array_equal(want.arrays[k], got.arrays[k]) for k in want.arrays)
    assert want.meta == got.meta
    assert rows(tmp_path / "learner" / "train.csv") == rows(tmp_path / "train" / "train.csv")
    assert (tmp_path / "learner" / "eval.csv").read_text() == (tmp_path / "train" / "eval.csv").read_text()
    saved = np.load(tmp_path / "learner" / "policy.npz")
    assert all(np.array_equal(saved[k], want.arrays[k]) for k in want.arrays)
    w = Weights.from_body(open_envelope(puts[-3][1], SWARM, MAX_WEIGHTS_PAYLOAD).body)
    assert w.version == 1 and all(np.array_equal(w.arrays[k], want.arrays[k]) for k in want.arrays)
    reports = [unpack_map(open_envelope(p, SWARM).body, {"ev": str}) for k, p in puts if k == KEYS.learn_report]
    assert [(r["ev"], r["version"], r["episode"]) for r in reports] == [("weights", 0, 0), ("weights", 1, 2), ("done", 1, 2)]
    # a transition after the run's last episode is refused
    svc.on_transition(*transition_payload(next(transitions_of(ro, SEEDS, first=2))), now=0.0)
    assert svc.counts()["refused"] == {"run-over": 1}
    # WHEN a learner resumes `dorl train`'s run folder THEN it goes on from its checkpoint
    longer = LEARN.model_copy(update={"episodes": 4})
    again = build_learner_trainer(CFG, longer, V, NamedSelector.of("epos"), tmp_path / "train", resume=True,
                                  tensorboard=False)
    try:
        resumed = LearnerService(again, KEYS, 2, lambda k, p: None, mode="sync")
        assert (resumed.version, again.episode) == (1, 2)
        resumed.on_transition(*transition_payload(next(transitions_of(ro, SEEDS, version=1))), now=0.0)
        assert resumed.counts()["refused"] == {"late": 1}, "episodes before the checkpoint were learned from"
    finally:
        again.close()


def test_the_service_checkpoints_every_update_so_a_restart_goes_on_at_the_version_it_published(tmp_path):
    # GIVEN a run that `dorl train` would checkpoint only every 1000 episodes
    cfg = LEARN.model_copy(update={"episodes": 4, "eval_interval": 0, "checkpoint_interval": 1000})
    trainer = build_learner_trainer(CFG, cfg, V, NamedSelector.of("epos"), tmp_path, tensorboard=False)
    puts: list[tuple[str, bytes]] = []
    svc = LearnerService(trainer, KEYS, 1, lambda k, p: puts.append((k, p)), mode="sync")
    try:
        svc.start()
        assert (tmp_path / "checkpoint.pt").is_file(), "a checkpoint at start: a restart before update 1 resumes"
        ro = collect(WorldVecEnv(CFG, V, 2, NamedSelector.of("epos"), 0), trainer.learner.actor, None, SEEDS,
                     sample=True)
        for t in transitions_of(ro, SEEDS):
            svc.on_transition(*transition_payload(t), now=0.0)
        svc.on_tick()
        reports = [unpack_map(open_envelope(p, SWARM).body, {"ev": str}) for k, p in puts if k == KEYS.learn_report]
        assert (reports[-1]["ev"], reports[-1]["received"]) == ("received", [[0, 6], [1, 6]])
        n = len(puts)
        svc.on_tick()
        assert len(puts) == n, "no report on a tick when nothing came in"
        # WHEN update 1 is made and published, and the learner is killed before checkpoint_interval
        update = svc.learn(svc.ready_batch(0.0))
        svc.published(update)
    finally:
        trainer.close()  # no stop(): as a SIGKILL, nothing written on the way out
    # THEN a new incarnation on the folder resumes at version 1 and publishes the very same weights
    again = build_learner_trainer(CFG, cfg, V, NamedSelector.of("epos"), tmp_path, resume=True, tensorboard=False)
    try:
        resumed = LearnerService(again, KEYS, 2, lambda k, p: None, mode="sync")
        resumed.start()
        assert (resumed.version, again.episode) == (1, 2)
        digest = lambda payload: Weights.from_body(open_envelope(payload, SWARM, MAX_WEIGHTS_PAYLOAD).body).digest
        assert digest(resumed.latest) == digest(update.payload)
    finally:
        again.close()


def test_the_service_refuses_what_is_no_drones_transition(tmp_path):
    trainer = build_learner_trainer(CFG, LEARN.model_copy(update={"eval_interval": 0}), V, NamedSelector.of("epos"),
                                    tmp_path, tensorboard=False)
    svc = LearnerService(trainer, KEYS, 1, lambda k, p: None)
    good = Transition(0, 5, 0, 1, 0, np.zeros(trainer.env.obs_dim, dtype=np.float32), 2, 0.0, False)
    try:
        key, payload = transition_payload(good)
        svc.on_transition(KEYS.learn_transition("2"), payload, 0.0)  # on another drone's key
        svc.on_transition(*transition_payload(good, kind=Kind.WORLD), 0.0)
        svc.on_transition(key, b"\xc1garbage", 0.0)
        svc.on_transition(*transition_payload(Transition(0, 5, 0, 1, 0, np.zeros(3, dtype=np.float32), 2, 0.0,
                                                         False)), 0.0)
        svc.on_transition(*transition_payload(good, sender="9"), 0.0)  # no drone of this swarm
        svc.on_transition(key, payload, 0.0)
        svc.on_transition(key, payload, 0.0)
        svc.on_world_report(Envelope(SWARM, Kind.REPORT, "3", 1, 0, 0, "", -1, pack_map({"ev": "episode"})).encode())
    finally:
        trainer.close()
    assert svc.counts()["refused"] == {"unknown-sender": 3, "not-msgpack": 1, "bad-shape": 1, "duplicate": 1,
                                       "bad-sender": 1}


# --- `dorl learner` over Zenoh --------------------------------------------------------------------


class Client:
    """A Zenoh session in the test, speaking to the learner the way drones and the orchestrator do."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self.alive = threading.Event()
        self.reports: queue.Queue = queue.Queue()
        self.weights: queue.Queue = queue.Queue()
        s = self.session
        self._subs = [
            s.liveliness().declare_subscriber(KEYS.learn_alive_all, lambda _s: self.alive.set(), history=True),
            s.declare_subscriber(KEYS.learn_report, lambda x: self.reports.put(bytes(x.payload.to_bytes()))),
            s.declare_subscriber(KEYS.learn_weights, lambda x: self.weights.put(bytes(x.payload.to_bytes()))),
        ]

    def send(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def latest(self) -> Weights:
        replies = [r for r in self.session.get(KEYS.learn_latest, timeout=10) if r.ok is not None]
        assert len(replies) == 1, replies
        env = open_envelope(bytes(replies[0].ok.payload.to_bytes()), SWARM, MAX_WEIGHTS_PAYLOAD)
        assert env.kind is Kind.LEARN and env.sender == LEARNER_SENDER
        return Weights.from_body(env.body)

    def report(self, ev: str, timeout: float = 60) -> dict:
        while True:
            env = open_envelope(self.reports.get(timeout=timeout), SWARM)
            body = unpack_map(env.body, {"ev": str})
            if env.sender == LEARNER_SENDER and body["ev"] == ev:
                return body

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


@pytest.mark.timeout(180)
@pytest.mark.xdist_group("swarm")
def test_dorl_learner_counts_hostile_transitions_learns_and_serves_its_weights(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"
    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        client = Client(endpoint)
        try:
            learner = kids.spawn("learner", dorl_command(
                "learner", "--swarm", SWARM, "--connect", endpoint, "--drones", "3", "--periods", "2",
                "--episodes", "1", "--seed", "4", "--sync", "--out", str(out), "--set", "learner.envs=1",
                "--set", "learner.workers=0", "--set", "learner.eval_interval=0", "--set", "learner.hidden=8",
                "--set", "learner.epochs=1", "--no-tensorboard"))
            log = tmp_path / "learner.log"
            assert client.alive.wait(60), f"the learner did not come up:\n{log.read_text() if log.exists() else ''}"
            # GIVEN the learner's untrained weights, fetched as a late joiner would
            first = client.latest()
            assert first.version == 0 and first.policy().obs_dim == 199
            D, seed = 199, episode_seed(4, 0)
            ok = [Transition(0, seed, t, u, 0, np.full(D, 0.1 * u, dtype=np.float32), (t + u) % 9, -0.5 * t, t == 1)
                  for t in range(2) for u in range(3)]
            # WHEN hostile transitions arrive before the drones' own
            bad_obs = np.full(D, np.nan, dtype=np.float32)
            client.send(*transition_payload(ok[0], sender="2"))  # drone 0's transition from drone 2
            client.send(*transition_payload(Transition(0, seed, 0, 1, 0, bad_obs, 1, 0.0, False)))
            client.send(*transition_payload(Transition(0, seed, 0, 1, 3, ok[1].obs, 1, 0.0, False)))  # never published
            client.send(KEYS.learn_transition("1"), b"\x00 not an envelope")
            for t in ok:
                client.send(*transition_payload(t))
            # THEN it refuses and counts them, learns from the episode and publishes version 1
            report = client.report("weights")
            while report["version"] < 1:
                report = client.report("weights")
            assert report["episode"] == 1 and report["masked"] == 0 and report["episodes"] == [0]
            assert report["refused"] == {"unknown-sender": 1, "nan": 1, "future-version": 1, "not-msgpack": 1}
            pushed = [Weights.from_body(open_envelope(client.weights.get(timeout=30), SWARM, MAX_WEIGHTS_PAYLOAD).body)
                      for _ in range(2)]
            assert [w.version for w in pushed] == [0, 1], "each version put on learn/weights as it is made"
            assert client.report("done")["version"] == 1
            assert client.latest().digest == pushed[-1].digest != first.digest
            learner.proc.send_signal(signal.SIGTERM)
            assert learner.proc.wait(timeout=30) == 0, log.read_text()
        finally:
            client.close()
    assert (out / "checkpoint.pt").is_file() and (out / "policy.npz").is_file()
    with (out / "train.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [1]


@pytest.mark.timeout(180)
@pytest.mark.xdist_group("swarm")
def test_dorl_learner_killed_and_started_again_resumes_if_present(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run"  # not there yet: --resume-if-present starts the run
    argv = dorl_command("learner", "--swarm", SWARM, "--connect", endpoint, "--drones", "3", "--periods", "2",
                        "--episodes", "2", "--seed", "4", "--sync", "--out", str(out), "--set", "learner.envs=1",
                        "--set", "learner.workers=0", "--set", "learner.eval_interval=0", "--set", "learner.hidden=8",
                        "--set", "learner.epochs=1", "--no-tensorboard", "--resume-if-present")
    D, seed = 199, episode_seed(4, 0)
    episode0 = [Transition(0, seed, t, u, 0, np.full(D, 0.1 * u, dtype=np.float32), (t + u) % 9, -0.5 * t, t == 1)
                for t in range(2) for u in range(3)]
    with Children(log_dir=str(tmp_path)) as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        client = Client(endpoint)
        try:
            first = kids.spawn("learner", [*argv, "--incarnation", "1"])
            assert client.report("weights")["version"] == 0, (tmp_path / "learner.log").read_text()
            for t in episode0:
                client.send(*transition_payload(t))
            report = client.report("weights")
            while report["version"] < 1:
                report = client.report("weights")
            v1 = client.latest()
            # WHEN it is killed (no checkpoint on the way out) and started again the same way
            first.proc.send_signal(signal.SIGKILL)
            first.proc.wait(timeout=30)
            kids.spawn("learner", [*argv, "--incarnation", "2"])
            # THEN it goes on at version 1, episode 1, with the same weights, and learns on
            report = client.report("weights")
            assert (report["version"], report["episode"], report["episodes"]) == (1, 1, [])
            assert client.latest().digest == v1.digest
            seed1 = episode_seed(4, 1)
            for t in episode0:
                client.send(*transition_payload(Transition(1, seed1, t.t, t.drone, 1, t.obs, t.action, t.reward,
                                                           t.done)))
            assert client.report("done")["version"] == 2
        finally:
            client.close()
    with (out / "train.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [1, 2]
