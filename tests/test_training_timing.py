"""The timing fields that benchmarks/bench_swarm_train.py reads: the learner's weights report
says where an update's seconds went, and `swarm train`'s report averages the drones' phases."""

from __future__ import annotations

import time

import pytest

from dorl_runtime.agent.envelope import Envelope, Kind, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.flight import EpisodeLog
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning_protocol import Transition
from dorl_runtime.agent.world_protocol import WORLD_SENDER
from dorl_runtime.config import apply_overrides, build_config
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.rollout import collect
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.vecenv import WorldVecEnv, episode_seed
from dorl_runtime.learner.service import LearnerService, build_learner_trainer
from dorl_runtime.methods.selectors import NamedSelector
from dorl_runtime.swarm.fly import EpisodeAccount
from dorl_runtime.swarm.train import _drone_timing

SWARM = "ttime"
KEYS = Keys(SWARM)
STEPS = ("replay_s", "ppo_s", "record_s", "eval_s", "checkpoint_s", "encode_s")


def test_the_weights_report_splits_the_update_into_its_steps(tmp_path):
    # GIVEN a learner in memory that evaluates at its one update, and the episodes of version 0
    cfg = apply_overrides(build_config({}), ["drones=3", "periods=2"])
    learn = LearnerConfig(episodes=2, envs=2, workers=0, eval_interval=2, eval_episodes=2, hidden=8, epochs=1)
    values = load_testbed("dense").values
    seeds = [episode_seed(learn.seed, k) for k in range(2)]
    trainer = build_learner_trainer(cfg, learn, values, NamedSelector.of("epos"), tmp_path, tensorboard=False)
    env = WorldVecEnv(cfg.model_copy(update={"split": "train"}), values, 2, NamedSelector.of("epos"), 0)
    puts: list[tuple[str, bytes]] = []
    svc = LearnerService(trainer, KEYS, 1, lambda k, p: puts.append((k, p)), mode="sync", world_metrics=True)
    try:
        svc.start()
        ro = collect(env, trainer.learner.actor, trainer.learner.critic, seeds, sample=True)
        T, E, U = ro.actions.shape
        # WHEN the drones' transitions and the world's reports come in and the update is published
        for e in range(E):
            for t in range(T):
                for u in range(U):
                    tr = Transition(e, seeds[e], t, u, 0, ro.obs[t, e, u], int(ro.actions[t, e, u]),
                                    float(ro.rewards[t, e, u]), t == T - 1)
                    payload = Envelope(SWARM, Kind.LEARN, str(u), 1, e, 0, "", t, tr.to_body()).encode()
                    svc.on_transition(KEYS.learn_transition(str(u)), payload, now=0.0)
            info = ro.episodes[e]
            body = {"ev": "episode", "episode": e, "metrics": info["episode"], "start": info["start"]}
            svc.on_world_report(Envelope(SWARM, Kind.REPORT, WORLD_SENDER, 1, e, 0, "", -1, pack_map(body)).encode())
        batch = svc.ready_batch(0.0)
        svc.busy = True
        update = svc.learn(batch)
        svc.busy = False
        svc.published(update)
    finally:
        env.close()
        trainer.close()
    # THEN its weights report says where the update's seconds went, each step counted once
    reports = [unpack_map(open_envelope(p, SWARM).body, {"ev": str}) for k, p in puts if k == KEYS.learn_report]
    timing = next(r for r in reports if r["ev"] == "weights" and r["version"] == 1)["timing"]
    assert set(timing) == {*STEPS, "publish_s", "assemble_s"}
    assert all(v >= 0 for v in timing.values()), timing
    assert timing["eval_s"] > 0 and timing["checkpoint_s"] > 0, "this update evaluated and checkpointed"
    assert timing["assemble_s"] > 0, "the transitions were taken in"
    assert sum(timing[k] for k in STEPS) == pytest.approx(update.seconds, rel=1e-6)
    # the timing starts over at the next update
    assert svc.assemble_s == 0.0


def test_the_swarm_report_averages_the_drones_phases_and_takes_the_slowest_drone():
    # GIVEN two episodes of two drones, as their `flown` reports carry them
    def flown(decide: float, epos: float) -> dict:
        log = EpisodeLog(0)
        log.timing.update({"decide": decide, "epos": epos})
        return log.as_report()

    first = EpisodeAccount(0, 1, flown={0: flown(0.1, 1.0), 1: flown(0.3, 2.0)})
    second = EpisodeAccount(1, 2, flown={0: flown(0.2, 3.0), 1: {"ev": "flown"}})  # an older drone: no timing
    # WHEN the report sums them up THEN the mean over the accounts that carry timing, and per
    # episode the slowest drone, averaged
    got = _drone_timing([first, second])
    assert got["accounts"] == 3
    assert got["mean_s"] == pytest.approx({"decide": 0.2, "epos": 2.0})
    assert got["slowest_s"] == pytest.approx({"decide": 0.25, "epos": 2.5})
    assert _drone_timing([]) == {"mean_s": {}, "slowest_s": {}, "accounts": 0}


def test_an_episode_log_adds_up_each_phase():
    log = EpisodeLog(3)
    t0 = time.perf_counter()
    t1 = log.took("sense", t0)
    t2 = log.took("sense", t1)
    assert log.timing["sense"] == pytest.approx(t2 - t0)
    assert log.as_report()["timing"] == {"sense": log.timing["sense"]}
