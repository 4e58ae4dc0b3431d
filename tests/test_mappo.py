"""The MAPPO baseline: the padded timeslot vec env, and train + evaluate end to end (tiny)."""

import csv
import json

import numpy as np
import pytest
import torch

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.mappo_trainer import build_mappo_trainer
from dorl_runtime.coordinator.trainer import TIMING_COLUMNS
from dorl_runtime.env.timeslot import TimeslotWorld
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.vecenv import TimeslotVecEnv, VecMultiAgentEnv
from dorl_runtime.env.world import World, WorldError
from cli_helpers import dorl

TINY = ["--drones", "3", "--periods", "2"]
TINY_LEARNER = ["--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
                "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1"]


@pytest.fixture(scope="module")
def values():
    return load_testbed("dense").values


def test_episodes_last_exactly_periods_times_minutes_and_rewards_match_the_outcomes(values):
    cfg = ScenarioConfig(drones=4, periods=3)
    env = TimeslotVecEnv(cfg, values, 2)
    assert isinstance(env, VecMultiAgentEnv) and env.horizon == 3 * 30
    env.reset([5, 6])
    rng = np.random.default_rng(0)
    total = np.zeros((2, 4))
    for t in range(env.horizon):
        res = env.step(rng.integers(0, 9, (2, 4)))
        total += res.rewards
        assert res.dones.all() == (t == env.horizon - 1) and res.dones.any() == res.dones.all()
    outcomes = [i["outcomes"] for i in env.last_infos]
    assert all(len(o) == 3 for o in outcomes)
    # the rewards handed out are the periods' rewards, nothing from the padding
    assert total == pytest.approx(np.array([sum(o.rewards for o in oc) for oc in outcomes]))
    assert all(0 <= i["padded_steps"] < env.horizon for i in env.last_infos)


def test_mappo_trains_two_updates_and_evaluates_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = dorl("train", "--method", "mappo", "--episodes", "4", "--seed", "1", "--out", str(out),
                "--no-progress", "--json", *TINY, *TINY_LEARNER)
    summary = json.loads(proc.stdout)
    assert summary["episodes"] == 4 and set(summary["eval"]) >= {"overall", "efficiency"}
    assert (out / "policy.npz").is_file() and (out / "checkpoint.pt").is_file()
    ev = json.loads(dorl("evaluate", "--method", "mappo", "--checkpoint", str(out), "--seeds", "2", "--json",
                         *TINY).stdout)
    assert ev["method"] == "mappo" and ev["seeds"] == 2
    assert set(ev["metrics"]) == {"efficiency", "accuracy", "mismatch", "energy", "overall", "coverage", "battery_left"}
    # the trainer's last evaluation (seeds 0, 1 of the eval split) is what `dorl evaluate` prints
    assert ev["metrics"]["overall"]["mean"] == pytest.approx(summary["eval"]["overall"], abs=1e-9)
    # a do-rl policy is refused with a clear error
    bad = dorl("evaluate", "--method", "do-rl", "--checkpoint", str(out), "--seeds", "1", *TINY, check=False)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_padded_steps_are_flagged_invalid_and_carry_no_reward(values):
    cfg = ScenarioConfig(drones=4, periods=3)
    env = TimeslotVecEnv(cfg, values, 2)
    assert env.obs_static_dims == env._slots[0].world.world.obs_dim  # the period observation leads
    env.reset([5, 6])
    rng = np.random.default_rng(1)
    valid, rewards = [], []
    for _ in range(env.horizon):
        res = env.step(rng.integers(0, 9, (2, 4)))
        valid.append(res.valid)
        rewards.append(res.rewards)
    valid, rewards = np.array(valid), np.array(rewards)
    assert [int((~valid[:, e]).sum()) for e in range(2)] == [i["padded_steps"] for i in env.last_infos]
    assert (~valid).any() and np.all(rewards[~valid] == 0)


def test_the_timeslot_world_flies_the_same_episodes_without_a_plan_book(values):
    # MAPPO's world never generates DO-RL's plans (a world that may, generates them only in
    # step(), which the timeslot world never calls), so nothing a MAPPO episode sees changes
    cfg = ScenarioConfig(drones=4, periods=2)
    lean, full = TimeslotWorld(cfg, values), TimeslotWorld(cfg, values)
    full.world = World(cfg, values, selector=None)
    rng = np.random.default_rng(2)
    for w in (lean, full):
        w.reset(seed=11)
    assert lean.world.start == full.world.start
    with pytest.raises(WorldError, match="generates no plans"):
        lean.world.plans(np.zeros(4, dtype=int))
    assert full.world.plans(np.zeros(4, dtype=int)).total == 4 * cfg.plans.per_group
    while not lean.done:
        acts = rng.integers(0, 9, 4)
        (r1, o1), (r2, o2) = lean.step(acts), full.step(acts)
        assert np.array_equal(r1, r2) and np.array_equal(lean.observations(), full.observations())
        assert (o1 is None) == (o2 is None) and (o1 is None or o1.metrics == o2.metrics)
    assert full.done


def test_mappo_trains_with_the_bptt_kernel_and_resumes_bit_for_bit(values, tmp_path):
    scen = ScenarioConfig(drones=3, periods=2)
    learn = LearnerConfig(episodes=6, envs=2, workers=0, hidden=8, epochs=1, minibatch=30, eval_interval=0,
                          checkpoint_interval=2, seed=5)

    def train(out, learner=learn, resume=False):
        trainer = build_mappo_trainer(scen, learner, values, out, resume=resume, tensorboard=False)
        try:
            assert trainer.learner.kernel == "bptt" and trainer.cfg.recurrent_kernel == "bptt"
            trainer.train()
            return trainer.learner.state_dict()
        finally:
            trainer.close()

    def rows(out):
        with (out / "train.csv").open(newline="") as f:
            return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in csv.DictReader(f)]

    full = train(tmp_path / "full")
    part = tmp_path / "part"
    train(part, learn.model_copy(update={"episodes": 4}))
    # a resume may change the update threads (speed only) and collects the prefetched rollout again
    resumed = train(part, learn.model_copy(update={"update_threads": 1}), resume=True)
    for net in ("actor", "critic"):
        for k in full[net]:
            assert torch.equal(full[net][k], resumed[net][k]), f"{net}.{k}"
    assert full["value_norm"] == resumed["value_norm"]
    assert rows(part) == rows(tmp_path / "full")


def test_the_bptt_rollout_takes_the_actors_states_and_log_probabilities_from_the_numpy_policy(values):
    # GIVEN the MAPPO trainer's actor, with a head that makes its policy far from uniform
    from dorl_runtime.coordinator.rollout import collect

    scen = ScenarioConfig(drones=3, periods=2)
    learn = LearnerConfig(episodes=4, envs=2, workers=0, hidden=8, eval_interval=0, seed=2, head_gain=2.0)
    trainer = build_mappo_trainer(scen, learn, values, None, tensorboard=False)
    try:
        actor, seeds = trainer.learner.actor, [11, 12]
        # WHEN a rollout records them from the numpy policy that acted, or steps the torch actor
        fast = collect(trainer.env, actor, None, seeds, sample=True, torch_actor=False)
        ref = collect(trainer.env, actor, None, seeds, sample=True)
        # THEN the episodes are the same and the records agree up to float rounding (float64 numpy)
        assert np.array_equal(fast.actions, ref.actions) and np.array_equal(fast.obs, ref.obs)
        assert np.array_equal(fast.rewards, ref.rewards) and np.array_equal(fast.mask, ref.mask)
        assert fast.logp.dtype == ref.logp.dtype == np.float32 and fast.actor_h.dtype == np.float32
        np.testing.assert_allclose(fast.logp, ref.logp, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(fast.actor_h, ref.actor_h, rtol=1e-5, atol=1e-6)
        assert fast.logp.std() > 0.1 and np.abs(fast.actor_h).max() > 0.1  # non-trivial records
        with pytest.raises(ValueError, match="critic=None"):
            collect(trainer.env, actor, trainer.learner.critic, seeds, sample=True, torch_actor=False)
    finally:
        trainer.close()
