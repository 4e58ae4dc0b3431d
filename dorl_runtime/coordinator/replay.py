"""A `Rollout` rebuilt from what a swarm's drones sent the learner: their transitions.

In process, `rollout.collect` steps the worlds and the torch networks side by side. In a swarm
the drones stepped the world themselves and sent (obs, action, reward) per period; what PPO
still needs — the actor's hidden states and log π_old of the actions taken, the critic's values
and hidden states — is recomputed here by replaying the networks over those observations, one
step at a time, with exactly the (1, E, U, D) batches `collect` uses (both call
`rollout.network_step`). The same observations and actions in the same batch shapes give the
same bits, so an update on a replayed rollout is the update `dorl train` makes.

Steps the learner never received (a drone died mid-episode, its transition was dropped) come in
with mask 0: their observation, action and reward are zeros, the networks still run over them
(their rows of the batch are independent of the others' in the actor; the critic sees a zero
observation in the joint input) and PPO counts them for nothing (`Rollout.mask`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dorl_runtime.coordinator.rollout import Rollout, assemble, network_step


class ReplayError(ValueError):
    """The arrays handed in do not make one rollout (shapes, dtypes)."""


def _check(obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
           mask: np.ndarray | None, obs_dim: int) -> None:
    if obs.ndim != 4 or obs.shape[-1] != obs_dim:
        raise ReplayError(f"obs must be (T, E, U, {obs_dim}), got {obs.shape}")
    T, E, U, _ = obs.shape
    for name, a, shape in (("actions", actions, (T, E, U)), ("rewards", rewards, (T, E, U)), ("dones", dones, (T, E))):
        if a.shape != shape:
            raise ReplayError(f"{name} must be {shape}, got {a.shape}")
    if mask is not None and mask.shape != (T, E, U):
        raise ReplayError(f"mask must be {(T, E, U)}, got {mask.shape}")


@torch.no_grad()
def replay_rollout(
    actor: torch.nn.Module,
    critic: torch.nn.Module | None,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    dones: np.ndarray,
    mask: np.ndarray | None = None,
    episodes: list[dict[str, Any]] | None = None,
) -> Rollout:
    """The rollout of E episodes of T steps of U drones: obs (T, E, U, D) float32, actions
    (T, E, U) int64, rewards (T, E, U) float64, dones (T, E) bool, mask (T, E, U) float32 (1 a
    step received, 0 one missing; None: all received). `critic` None: its values are filled in
    later (`PPOLearner.fill_values`), as `collect` leaves them."""
    obs = np.ascontiguousarray(obs, dtype=np.float32)
    actions = np.ascontiguousarray(actions, dtype=np.int64)
    rewards = np.ascontiguousarray(rewards, dtype=np.float64)
    dones = np.ascontiguousarray(dones, dtype=bool)
    mask = None if mask is None else np.ascontiguousarray(mask, dtype=np.float32)
    _check(obs, actions, rewards, dones, mask, actor.obs_dim)
    T, E, U, _ = obs.shape
    ha = actor.initial_state(E * U)
    hc = critic.initial_state(E * U) if critic is not None else None
    rec: dict[str, list] = {k: [] for k in ("obs", "actions", "logp", "values", "rewards", "dones", "ah", "ch")}
    for t in range(T):
        # a fresh (E, U, D) array per step, as the env hands `collect` one
        step_obs = obs[t].copy()
        ha, hc = network_step(actor, critic, step_obs, actions[t], ha, hc, rec)
        rec["obs"].append(step_obs)
        rec["actions"].append(actions[t])
        rec["rewards"].append(rewards[t])
        rec["dones"].append(dones[t])
    return assemble(rec, list(episodes) if episodes is not None else [{} for _ in range(E)], ha.shape, mask)
