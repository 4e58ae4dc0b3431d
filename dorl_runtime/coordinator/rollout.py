"""Collecting experience: one batched policy call per step over a `VecMultiAgentEnv`
(`dorl_runtime.env.vecenv`), into a time-major `Rollout`.

The actions are those the drones themselves would take: the current actor exported to the numpy
policy a drone ships (`NumpyPolicy`, row-independent), drone u of episode e sampling at step t
with its own uniform `env.streams.action_uniform(seed_e, u, t)` (`action_uniforms` draws them
all at once). So a swarm of drone processes, each knowing only its id and the episode seed,
picks exactly the actions of `dorl train`. The torch actor runs alongside for what PPO needs of
it: hidden states and log π_old of those actions — or, with `torch_actor=False` (the bptt kernel,
MAPPO), the numpy policy that acted records them itself (its float64 states and probabilities,
rounded to float32: the torch actor's up to float rounding), which saves a second forward pass
per step.

An env whose worker processes fly whole episodes (`WorldVecEnv.runs_episodes`) gets the exported
actor instead of one call per step (`start_collect`, then `finish_collect`): its workers run the
same loop on their own worlds' rows, the torch networks then step over the records. The same
rollout, bit for bit, without a round trip per step, and the caller is free while they fly.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.coordinator.policy import export_policy
from dorl_runtime.env.streams import action_uniforms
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


def policy_actions(
    policy: NumpyPolicy, obs: np.ndarray, state: np.ndarray, uniforms: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E, U) actions of the numpy policy on (E, U, D) observations, sampled with the (E, U)
    uniforms (the most likely action with None), the next state and the (E·U, A) probabilities."""
    E, U, _ = obs.shape
    ids = np.tile(np.arange(U), E) if policy.agent_ids else None
    flat = None if uniforms is None else uniforms.reshape(E * U)
    actions, probs, state = policy.act(obs.reshape(E * U, -1), state, ids=ids, uniforms=flat)
    return actions.reshape(E, U), state, probs


@torch.no_grad()
def collect(
    env: VecMultiAgentEnv,
    actor: torch.nn.Module,
    critic: torch.nn.Module | None,
    seeds: Sequence[int],
    sample: bool,
    timings: dict[str, float] | None = None,
    torch_actor: bool = True,
) -> Rollout:
    """Run one episode in each of len(seeds) envs with the current actor (sampling each drone's
    action from its own stream, or the most likely action when not `sample`) and record
    everything PPO needs; `torch_actor=False`: the hidden states and log π_old from the numpy
    policy that acted instead of a torch actor step (module docstring)."""
    if not torch_actor and critic is not None:
        raise ValueError("torch_actor=False records no critic values: pass critic=None (fill them in later)")
    pending = start_collect(env, actor, seeds, sample, torch_actor)
    if pending is not None:
        return finish_collect(pending, actor, critic, timings)
    t_policy = 0.0
    t_env = 0.0
    t0 = time.perf_counter()
    obs = env.reset(seeds)
    t_env += time.perf_counter() - t0
    E, U = obs.shape[0], env.n_agents
    policy = export_policy(actor)
    state = policy.initial_state(E * U)
    ha = actor.initial_state(E * U)
    hc = critic.initial_state(E * U) if critic is not None else None
    rec: dict[str, list] = {k: [] for k in ("obs", "actions", "logp", "values", "rewards", "dones", "ah", "ch", "valid")}
    episodes: list[dict[str, Any]] = [{} for _ in range(E)]
    for t in range(env.horizon):
        t0 = time.perf_counter()
        if torch_actor:
            actions, state, _ = policy_actions(policy, obs, state, action_uniforms(seeds, U, t) if sample else None)
            ha, hc = network_step(actor, critic, obs, actions, ha, hc, rec)
        else:
            rec["ah"].append(state.astype(np.float32))
            actions, state, probs = policy_actions(policy, obs, state, action_uniforms(seeds, U, t) if sample else None)
            taken = np.take_along_axis(probs, actions.reshape(-1, 1), -1).reshape(E, U)
            rec["logp"].append(np.log(taken).astype(np.float32))
        t_policy += time.perf_counter() - t0
        t0 = time.perf_counter()
        res = env.step(actions)
        t_env += time.perf_counter() - t0
        rec["obs"].append(obs)
        rec["actions"].append(actions)
        rec["rewards"].append(res.rewards)
        rec["dones"].append(res.dones)
        if res.valid is not None:
            rec["valid"].append(np.broadcast_to(np.asarray(res.valid, dtype=bool).reshape(E, -1), (E, U)))
        for e, info in enumerate(res.infos):
            if "episode" in info:
                episodes[e] = info
        obs = res.obs
        _check_horizon(env, res.dones, t)
    if timings is not None:
        timings["policy"] = timings.get("policy", 0.0) + t_policy
        timings["env"] = timings.get("env", 0.0) + t_env
    return assemble(rec, episodes, ha.shape)


def _check_horizon(env: VecMultiAgentEnv, dones: np.ndarray, t: int) -> None:
    if dones.any():
        if not dones.all() or t != env.horizon - 1:
            raise RuntimeError(
                f"episodes must all last horizon={env.horizon} steps; some ended at step {t + 1}"
            )


@dataclass
class PendingRollout:
    """A rollout whose episodes the env's workers are flying (`start_collect`)."""

    env: Any
    seeds: list[int]
    torch_actor: bool
    started_s: float  # seconds `start_collect` took


def start_collect(env: VecMultiAgentEnv, actor: torch.nn.Module, seeds: Sequence[int], sample: bool,
                  torch_actor: bool = True) -> PendingRollout | None:
    """Hand the episodes of a rollout to an env that flies whole episodes in its workers
    (`WorldVecEnv.start_episodes`) and return at once; None for any other env (`collect` steps
    it). The workers fly the numpy export of `actor` as `collect`'s loop would, each on its own
    worlds' rows (the policy is row-independent), so `finish_collect` returns the very rollout of
    that loop, bit for bit; meanwhile the caller may work (the trainer runs the critic's update)."""
    if not getattr(env, "runs_episodes", False):
        return None
    t0 = time.perf_counter()
    env.start_episodes(export_policy(actor), list(seeds), sample, record_policy=not torch_actor)
    return PendingRollout(env, [int(s) for s in seeds], torch_actor, time.perf_counter() - t0)


@torch.no_grad()
def finish_collect(pending: PendingRollout, actor: torch.nn.Module, critic: torch.nn.Module | None,
                   timings: dict[str, float] | None = None) -> Rollout:
    """The rollout `start_collect` started: the env's episode records, then the torch networks
    stepped over them as `collect`'s loop steps them (`network_step`, the same batches), for log
    π_old, the hidden states and the critic's values. `actor` must be the one that acted."""
    if not pending.torch_actor and critic is not None:
        raise ValueError("torch_actor=False records no critic values: pass critic=None (fill them in later)")
    t0 = time.perf_counter()
    got = pending.env.finish_episodes()
    t1 = time.perf_counter()
    T, E, U = got.actions.shape
    rec: dict[str, list] = {"obs": list(got.obs), "actions": list(got.actions), "rewards": list(got.rewards),
                            "dones": list(got.dones), "logp": [], "values": [], "ah": [], "ch": [], "valid": []}
    episodes: list[dict[str, Any]] = [{} for _ in range(E)]
    for t in range(T):
        for e, info in enumerate(got.infos[t]):
            if "episode" in info:
                episodes[e] = info
        _check_horizon(pending.env, got.dones[t], t)
    if pending.torch_actor:
        ha = actor.initial_state(E * U)
        hc = critic.initial_state(E * U) if critic is not None else None
        for t in range(T):
            ha, hc = network_step(actor, critic, got.obs[t], got.actions[t], ha, hc, rec)
        shape = tuple(ha.shape)
    else:
        assert got.states is not None and got.taken is not None
        rec["ah"] = list(got.states)
        rec["logp"] = [np.log(got.taken[t]).astype(np.float32) for t in range(T)]
        shape = tuple(got.states.shape[1:])
    if timings is not None:
        # the trainer's own seconds: handing out, waiting, and the torch steps over the records
        timings["policy"] = timings.get("policy", 0.0) + time.perf_counter() - t1
        timings["env"] = timings.get("env", 0.0) + t1 - t0 + pending.started_s
    return assemble(rec, episodes, shape)


def network_step(actor: torch.nn.Module, critic: torch.nn.Module | None, obs: np.ndarray, actions: np.ndarray,
                 ha: torch.Tensor, hc: torch.Tensor | None, rec: dict[str, list]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One step of the torch networks on the (E, U, D) observations of E episodes — the hidden
    states before it, log π of the (E, U) actions taken, the critic's values — recorded into
    `rec`; the hidden states after it. Collection and `replay.replay_rollout` both step through
    here, so a rollout rebuilt from a swarm's transitions has the very batch shapes, and so the
    very bits, of one collected in process."""
    x = torch.from_numpy(obs)[None]
    rec["ah"].append(ha.numpy())
    logits, ha = actor(x, ha)
    logp_all = torch.log_softmax(logits[0], dim=-1).numpy()
    rec["logp"].append(np.take_along_axis(logp_all, actions[..., None], -1)[..., 0])
    if critic is not None:
        rec["ch"].append(hc.numpy())
        v, hc = critic(x, hc)
        rec["values"].append(v[0].numpy())
    return ha, hc


def assemble(rec: dict[str, list], episodes: list[dict[str, Any]], hidden_shape: tuple[int, ...],
             mask: np.ndarray | None = None) -> Rollout:
    """The `Rollout` of the per-step records (`network_step` and the env's steps); `mask`, when
    given, replaces the env's validity flags."""
    T = len(rec["obs"])
    E, U = rec["actions"][0].shape
    zeros = np.zeros((T, E, U), dtype=np.float32)
    if mask is None and rec.get("valid"):
        mask = np.stack(rec["valid"]).astype(np.float32)
    return Rollout(
        obs=np.stack(rec["obs"]),
        actions=np.stack(rec["actions"]),
        logp=np.stack(rec["logp"]).astype(np.float32),
        values=np.stack(rec["values"]).astype(np.float32) if rec["values"] else zeros,
        rewards=np.stack(rec["rewards"]),
        dones=np.stack(rec["dones"]),
        actor_h=np.stack(rec["ah"]),
        critic_h=np.stack(rec["ch"]) if rec["ch"] else np.zeros((T, *hidden_shape), dtype=np.float32),
        episodes=episodes,
        mask=mask,
    )
