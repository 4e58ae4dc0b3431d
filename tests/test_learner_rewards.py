"""Individual (paper) and team rewards in the advantages."""

import numpy as np

from dorl_runtime.coordinator.learner import PPOLearner
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.ppo import gae
from dorl_runtime.coordinator.rollout import Rollout


def rollout(T=4, E=2, U=3, D=5):
    rng = np.random.default_rng(0)
    z = np.zeros((T, E, U), np.float32)
    dones = np.zeros((T, E), bool)
    dones[-1] = True
    h = np.zeros((T, 2, E * U, 8), np.float32)
    return Rollout(rng.random((T, E, U, D), dtype=np.float32), np.zeros((T, E, U), np.int64), z, z,
                   rng.normal(size=(T, E, U)), dones, h, h)


def test_individual_rewards_are_each_drones_own():
    ro = rollout()
    adv, ret = PPOLearner(LearnerConfig(hidden=8, value_norm="none"), 5, 3, 9).advantages(ro)
    ref, _ = gae(ro.rewards, np.zeros_like(ro.rewards), np.broadcast_to(ro.dones[..., None], ro.rewards.shape),
                 np.zeros((2, 3)), 0.95, 0.95)
    np.testing.assert_allclose(adv, ref)
    assert not np.allclose(ret[..., 0], ret[..., 1])


def test_team_rewards_are_the_swarm_mean():
    ro = rollout()
    _, ret = PPOLearner(LearnerConfig(hidden=8, value_norm="none", reward_mode="team"), 5, 3, 9).advantages(ro)
    team = ro.rewards.mean(-1)
    np.testing.assert_allclose(ret[..., 1], ret[..., 0])
    np.testing.assert_allclose(ret[-1, :, 0], team[-1])
    np.testing.assert_allclose(ret[-2, :, 0], team[-2] + 0.95 * 0.95 * team[-1])  # V = 0: γλ
