"""PPO must learn the optimal joint action of a tiny cooperative task (and remember a signal).

The task implements `VecMultiAgentEnv` from scratch, which also shows the trainer runs any
environment that yields observations/actions/rewards for U agents per step.
"""

import numpy as np
import pytest

from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.rollout import collect
from dorl_runtime.coordinator.trainer import Trainer
from dorl_runtime.env.vecenv import VecMultiAgentEnv, VecStep


class RememberTheSignal:
    """U agents; at step 0 all see a common signal s ∈ {0, 1, 2} (one-hot), later steps show
    only a step marker. At every step the team earns 1 when every agent plays action s, and
    0.2 per agent that does otherwise; action 3 is never right. Optimal: play s throughout,
    which needs the recurrent state from step 1 on."""

    n_actions = 4
    horizon = 3
    K = 3

    def __init__(self, num_envs: int, n_agents: int = 2) -> None:
        self.num_envs, self.n_agents = num_envs, n_agents
        self.obs_dim = self.K + self.horizon

    def _obs(self) -> np.ndarray:
        E = len(self.signal)
        o = np.zeros((E, self.n_agents, self.obs_dim), np.float32)
        if self.t == 0:
            o[np.arange(E), :, self.signal] = 1.0
        if self.t < self.horizon:
            o[:, :, self.K + self.t] = 1.0
        return o

    def reset(self, seeds):
        self.signal = np.array([np.random.default_rng(s).integers(self.K) for s in seeds])
        self.t = 0
        return self._obs()

    def step(self, actions):
        right = actions == self.signal[:, None]
        team = np.where(right.all(1), 1.0, 0.2 * right.sum(1) / self.n_agents)
        self.t += 1
        done = np.full(len(actions), self.t == self.horizon)
        return VecStep(self._obs(), np.repeat(team[:, None], self.n_agents, 1), done, [{} for _ in actions])

    def describe(self):
        return {"env": "remember-the-signal", "agents": self.n_agents}

    def close(self):
        pass


def greedy_success(trainer: Trainer, env, seeds) -> float:
    ro = collect(env, trainer.learner.actor, None, seeds, sample=False)
    return float((ro.actions == env.signal[None, :, None]).mean())


def test_the_toy_env_satisfies_the_protocol():
    assert isinstance(RememberTheSignal(4), VecMultiAgentEnv)


def test_ppo_learns_the_optimal_joint_action():
    env = RememberTheSignal(num_envs=16)
    cfg = LearnerConfig(episodes=16 * 60, envs=16, workers=0, minibatch=12, epochs=4, lr=3e-3, critic_lr=3e-3,
                        hidden=32, eval_interval=0, checkpoint_interval=10_000, seed=1)
    trainer = Trainer(env, cfg)
    before = greedy_success(trainer, env, range(10_000, 10_060))
    rows = trainer.train()
    after = greedy_success(trainer, env, range(10_000, 10_060))
    # GIVEN a random start (a quarter of the actions right by chance)
    # WHEN trained for 60 updates
    # THEN the greedy team plays the signal at (nearly) every step, also after it disappeared
    assert before < 0.6
    assert after >= 0.95, f"success {after:.2f} after training (reward curve: {[round(r['reward'], 2) for r in rows[::10]]})"
    assert np.mean([r["reward"] for r in rows[-5:]]) > 2.5  # near the optimum of 3 per episode
