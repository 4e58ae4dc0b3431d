"""Whole episodes flown in the worker processes (`WorldVecEnv.start_episodes`) are, bit for bit,
the step-by-step loop of one policy call over all worlds per period: the rollouts, the records of
the numpy policy, the evaluations. And a flight the trainer never collects does not disturb the
commands after it."""

import numpy as np
import pytest
import torch

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.evaluators import PolicyEvaluator
from dorl_runtime.coordinator.critic import CentralCritic
from dorl_runtime.coordinator.policy import RecurrentActor, export_policy
from dorl_runtime.coordinator.rollout import collect, policy_actions
from dorl_runtime.env.streams import action_uniforms
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.vecenv import WorldVecEnv
from dorl_runtime.methods.selectors import NamedSelector
from dorl_runtime.policy.numpy_policy import NumpyPolicy

# EPOS itself (the selector that training uses), on a small swarm so that the test stays short
CFG = ScenarioConfig(drones=4, periods=3, plans={"per_group": 8}, split="train")
V = load_testbed("dense").values
SEEDS = [11, 12, 13]


@pytest.fixture(scope="module")
def envs():
    here = WorldVecEnv(CFG, V, 3, NamedSelector.of("epos"), workers=0)
    there = WorldVecEnv(CFG, V, 3, NamedSelector.of("epos"), workers=2)
    yield here, there
    here.close()
    there.close()


def networks(obs_dim, seed=3):
    torch.manual_seed(seed)
    # head gain 1: a policy far from uniform, so that sampling and argmax both matter
    actor = RecurrentActor(obs_dim, 9, 16, 2, True, 0, 1.0)
    critic = CentralCritic(obs_dim, CFG.drones, 16, 2, True, 0)
    return actor, critic


def step_loop(env, policy, seeds, sample):
    """The reference: the trainer's loop, one policy call over all worlds per period."""
    obs = env.reset(seeds)
    E, U = obs.shape[:2]
    state = policy.initial_state(E * U)
    out = {k: [] for k in ("obs", "actions", "rewards", "dones", "states", "taken")}
    last = None
    for t in range(env.horizon):
        out["states"].append(state.astype(np.float32))
        actions, state, probs = policy_actions(policy, obs, state, action_uniforms(seeds, U, t) if sample else None)
        out["taken"].append(np.take_along_axis(probs, actions.reshape(-1, 1), -1).reshape(E, U))
        res = env.step(actions)
        for k, v in (("obs", obs), ("actions", actions), ("rewards", res.rewards), ("dones", res.dones)):
            out[k].append(v)
        obs, last = res.obs, res.infos
    return {k: np.stack(v) for k, v in out.items()}, last


@pytest.mark.parametrize("sample", [True, False])
def test_episodes_in_the_workers_are_the_step_loop_bit_for_bit(envs, sample):
    here, there = envs
    actor, _ = networks(here.obs_dim)
    policy = export_policy(actor)
    ref, last = step_loop(here, policy, SEEDS, sample)
    there.start_episodes(policy, SEEDS, sample=sample, record_policy=True)
    got = there.finish_episodes()
    for k in ("obs", "actions", "rewards", "dones", "states", "taken"):
        a, b = ref[k], getattr(got, k)
        assert a.dtype == b.dtype and a.shape == b.shape, k
        assert np.array_equal(a, b), f"{k} differs"
    assert got.infos[-1] == last  # the episodes' metrics, every float equal
    assert all(info == {} for row in got.infos[:-1] for info in row)


@pytest.mark.parametrize("torch_actor", [True, False])
def test_a_rollout_collected_by_the_workers_is_the_in_process_one(envs, torch_actor):
    here, there = envs
    actor, critic = networks(here.obs_dim, seed=5)
    critic = critic if torch_actor else None
    a = collect(here, actor, critic, SEEDS[:2], sample=True, torch_actor=torch_actor)
    b = collect(there, actor, critic, SEEDS[:2], sample=True, torch_actor=torch_actor)  # a partial rollout
    for k in ("obs", "actions", "logp", "values", "rewards", "dones", "actor_h", "critic_h"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x, y), f"{k} differs"
    assert a.episodes == b.episodes and a.mask is None and b.mask is None


def test_evaluations_in_the_workers_are_the_in_process_ones(envs):
    here, there = envs
    actor, _ = networks(here.obs_dim, seed=8)
    policy = export_policy(actor)
    # 5 episodes on 3 envs: two batches, the second partial
    assert PolicyEvaluator(here, 5)(policy) == PolicyEvaluator(there, 5)(policy)


def test_a_flight_nobody_collects_does_not_disturb_what_follows(envs):
    here, there = envs
    actor, _ = networks(here.obs_dim)
    policy = export_policy(actor)
    there.start_episodes(policy, SEEDS, sample=True)
    # a reset answers with its own observations, not with the episodes still in flight
    assert np.array_equal(there.reset([1, 2]), here.reset([1, 2]))
    there.start_episodes(policy, SEEDS[:1], sample=False)
    assert set(there.timings()) >= {"world", "selection", "observe", "workers_wall", "policy"}
    with pytest.raises(RuntimeError, match="without start_episodes"):
        there.finish_episodes()
    # closing with episodes in flight neither hangs nor leaves a worker behind
    other = WorldVecEnv(CFG, V, 2, NamedSelector.of("epos"), workers=2)
    other.start_episodes(policy, SEEDS[:2], sample=True)
    procs = list(other._procs)
    other.close()
    assert all(not p.is_alive() and p.exitcode == 0 for p in procs)


def test_a_policy_pickles_as_its_arrays_and_unpickles_as_itself():
    import pickle

    actor, _ = networks(CFG.grid.cells * 3 + CFG.stations + 3)
    policy = export_policy(actor, {"note": "x"})
    back = pickle.loads(pickle.dumps(policy))
    assert isinstance(back, NumpyPolicy) and back.meta == policy.meta
    assert all(np.array_equal(back.arrays[k], v) and back.arrays[k].dtype == v.dtype for k, v in policy.arrays.items())


def test_only_an_env_with_workers_flies_episodes(envs):
    here, _ = envs
    assert not here.runs_episodes
    with pytest.raises(RuntimeError, match="worker processes"):
        here.start_episodes(export_policy(networks(here.obs_dim)[0]), SEEDS)
