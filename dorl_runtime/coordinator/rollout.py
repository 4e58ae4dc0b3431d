"""Collecting experience: one batched policy call per step over a `VecMultiAgentEnv`
(`dorl_runtime.env.vecenv`), into a time-major `Rollout`."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dorl_runtime.coordinator.numpy_policy import sample_actions, softmax
from dorl_runtime.env.vecenv import VecMultiAgentEnv


# -- collection -------------------------------------------------------------------------------


@dataclass
class Rollout:
    """One episode from each of E envs, time-major. Hidden states are those *before* step t."""

    obs: np.ndarray  # (T, E, U, D) float32
    actions: np.ndarray  # (T, E, U) int64
    logp: np.ndarray  # (T, E, U) float32, log π_old(a|o)
    values: np.ndarray  # (T, E, U) float32, critic output (normalised scale)
    rewards: np.ndarray  # (T, E, U) float64
    dones: np.ndarray  # (T, E) bool
    actor_h: np.ndarray  # (T, layers, E·U, hidden) float32
    critic_h: np.ndarray  # (T, layers, E·U, hidden) float32
    episodes: list[dict[str, Any]] = field(default_factory=list)  # per env: metrics, start
    # (T, E, U) float32, 1 = a real step, 0 = a no-op padded one (VecStep.valid); None: all real
    mask: np.ndarray | None = None
    segmented: Any = None  # the bptt kernel's view of `obs` (bptt.SegmentedObs), built once per rollout

    @property
    def steps(self) -> int:
        return self.obs.shape[0]

    @property
    def n_envs(self) -> int:
        return self.obs.shape[1]

    def episode_returns(self) -> np.ndarray:
        """(E,) undiscounted return per episode, averaged over the drones."""
        return self.rewards.sum(0).mean(-1)


@torch.no_grad()
def collect(
    env: VecMultiAgentEnv,
    actor: torch.nn.Module,
    critic: torch.nn.Module | None,
    seeds: Sequence[int],
    rng: np.random.Generator | None,
    timings: dict[str, float] | None = None,
) -> Rollout:
    """Run one episode in each of len(seeds) envs with the current actor (sampling with `rng`,
    or the most likely action when rng is None) and record everything PPO needs."""
    t_policy = 0.0
    t_env = 0.0
    t0 = time.perf_counter()
    obs = env.reset(seeds)
    t_env += time.perf_counter() - t0
    E, U = obs.shape[0], env.n_agents
    ha = actor.initial_state(E * U)
    hc = critic.initial_state(E * U) if critic is not None else None
    rec: dict[str, list] = {k: [] for k in ("obs", "actions", "logp", "values", "rewards", "dones", "ah", "ch", "valid")}
    episodes: list[dict[str, Any]] = [{} for _ in range(E)]
    for t in range(env.horizon):
        t0 = time.perf_counter()
        x = torch.from_numpy(obs)[None]
        rec["ah"].append(ha.numpy())
        logits, ha = actor(x, ha)
        logits = logits[0]
        logp_all = torch.log_softmax(logits, dim=-1).numpy()
        probs = softmax(logits.numpy())
        if rng is None:
            actions = probs.argmax(-1).astype(np.int64)
        else:
            actions = sample_actions(probs, rng.random((E, U)))
        if critic is not None:
            rec["ch"].append(hc.numpy())
            v, hc = critic(x, hc)
            rec["values"].append(v[0].numpy())
        t_policy += time.perf_counter() - t0
        t0 = time.perf_counter()
        res = env.step(actions)
        t_env += time.perf_counter() - t0
        rec["obs"].append(obs)
        rec["actions"].append(actions)
        rec["logp"].append(np.take_along_axis(logp_all, actions[..., None], -1)[..., 0])
        rec["rewards"].append(res.rewards)
        rec["dones"].append(res.dones)
        if res.valid is not None:
            rec["valid"].append(np.broadcast_to(np.asarray(res.valid, dtype=bool).reshape(E, -1), (E, U)))
        for e, info in enumerate(res.infos):
            if "episode" in info:
                episodes[e] = info
        obs = res.obs
        if res.dones.any():
            if not res.dones.all() or t != env.horizon - 1:
                raise RuntimeError(
                    f"episodes must all last horizon={env.horizon} steps; some ended at step {t + 1}"
                )
    if timings is not None:
        timings["policy"] = timings.get("policy", 0.0) + t_policy
        timings["env"] = timings.get("env", 0.0) + t_env
    T = len(rec["obs"])
    zeros = np.zeros((T, E, U), dtype=np.float32)
    return Rollout(
        obs=np.stack(rec["obs"]),
        actions=np.stack(rec["actions"]),
        logp=np.stack(rec["logp"]).astype(np.float32),
        values=np.stack(rec["values"]).astype(np.float32) if rec["values"] else zeros,
        rewards=np.stack(rec["rewards"]),
        dones=np.stack(rec["dones"]),
        actor_h=np.stack(rec["ah"]),
        critic_h=np.stack(rec["ch"]) if rec["ch"] else np.zeros((T, *ha.shape), dtype=np.float32),
        episodes=episodes,
        mask=np.stack(rec["valid"]).astype(np.float32) if rec["valid"] else None,
    )
