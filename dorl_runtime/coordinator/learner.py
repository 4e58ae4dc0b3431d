"""The PPO algorithm: the shared actor, the centralised critic, their optimisers and the update.

`PPOLearner.update(rollout, rng)` is one MAPPO update: GAE on the rollout (values
de-normalised), then `epochs` passes over minibatches of H joint transitions — recurrent chunks
of `chunk_length` steps started from the hidden states stored in the rollout — with the clipped
surrogate and entropy for the actor and the clipped (Huber) value loss on normalised targets for
the critic, each network with its own Adam and gradient clipping. All randomness comes from the
`rng` passed in, so an update is a pure function of (state, rollout, rng).

A rollout may carry a step mask (MAPPO's no-op padded minutes): masked steps count for nothing in
the losses (policy, value, entropy), the advantage standardisation and the value normaliser, and
GAE passes over them (`ppo.gae`). Without a mask (DO-RL) every step counts, as before.

Two kernels compute the same update (`LearnerConfig.recurrent_kernel`): `torch` (nn.GRU and
autograd; DO-RL's) and `bptt` (`bptt.py`: packed chunks, hand-written backpropagation through
time and a per-segment input projection; MAPPO's, about twice as fast on its 240-step episodes).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dorl_runtime.coordinator import bptt
from dorl_runtime.coordinator.adam import Adam
from dorl_runtime.coordinator.critic import CentralCritic
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.policy import NORM_EPS, RecurrentActor
from dorl_runtime.coordinator.ppo import (
    IdentityNorm,
    RunningNorm,
    categorical_entropy,
    clipped_surrogate_loss,
    gae,
    masked_mean,
    standardise,
    value_loss,
)
from dorl_runtime.coordinator.rollout import Rollout


def chunk_starts(T: int, length: int) -> np.ndarray:
    return np.arange(0, T, min(length, T))


def n_minibatches(E: int, T: int, cfg: LearnerConfig) -> int:
    """max(1, round(E·T / H)) minibatches, at most one per chunk (as the torch kernel splits)."""
    return int(min(E * len(chunk_starts(T, cfg.chunk_length)), max(1, round(E * T / cfg.minibatch))))


def _one_thread(fn):
    torch.set_num_threads(1)  # this thread's ops on one core, like the caller's
    return fn()


@dataclass
class _Packed:
    """One packed minibatch of the bptt kernel: Lp steps × N rows (chunk, agent)."""

    times: np.ndarray  # (Lp, B) time of each chunk step
    envs: np.ndarray  # (Lp, B) env of each chunk
    step_mask: np.ndarray  # (Lp, B, U)
    perm: np.ndarray  # (N,) packed row → chunk·U + agent
    counts: list[int]  # rows still running at each step
    row_times: torch.Tensor  # (Lp, N) time, env, agent of each packed row step
    row_envs: torch.Tensor
    row_agents: torch.Tensor
    rows: bptt.Rows  # the packed agent steps' inputs (actor, critic's own part)
    swarm_rows: bptt.Rows  # the chunks' swarm steps (Lp, B) (critic's joint part)
    col: torch.Tensor  # (N,) each packed row's chunk column
    mask: torch.Tensor  # (Lp, N)
    actor_h0: torch.Tensor  # (layers, N, H) hidden states at the chunk starts
    critic_h0: torch.Tensor


def resolve_kernel(cfg: LearnerConfig) -> str:
    """'auto' is the torch kernel here; the MAPPO trainer builder resolves it to 'bptt'."""
    return "torch" if cfg.recurrent_kernel == "auto" else cfg.recurrent_kernel


class PPOLearner:
    def __init__(self, cfg: LearnerConfig, obs_dim: int, n_agents: int, n_actions: int,
                 obs_static_dims: int = 0) -> None:
        self.cfg = cfg
        self.kernel = resolve_kernel(cfg)
        if not 0 <= obs_static_dims <= obs_dim:
            raise ValueError(f"obs_static_dims must be in 0..{obs_dim}, got {obs_static_dims}")
        self.obs_static_dims = int(obs_static_dims)
        torch.manual_seed(cfg.seed)  # network init is the only torch randomness
        ids = n_agents if cfg.agent_id else 0
        self.actor = RecurrentActor(obs_dim, n_actions, cfg.hidden, cfg.layers, cfg.feature_norm, ids, cfg.head_gain)
        self.critic = CentralCritic(obs_dim, n_agents, cfg.hidden, cfg.layers, cfg.feature_norm, ids)
        # torch.optim.Adam's arithmetic without its torch._dynamo import (coordinator/adam.py)
        self.actor_opt = Adam(self.actor.parameters(), lr=cfg.lr, eps=cfg.adam_eps, weight_decay=cfg.weight_decay)
        self.critic_opt = Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.adam_eps,
                               weight_decay=cfg.weight_decay)
        self.norm: RunningNorm | IdentityNorm = (
            RunningNorm(beta=cfg.value_norm_beta) if cfg.value_norm == "running" else IdentityNorm()
        )

    # -- the update -----------------------------------------------------------------------------

    def advantages(self, ro: Rollout) -> tuple[np.ndarray, np.ndarray]:
        """(advantages, returns) of a rollout; every episode ends inside it (fixed horizon), so
        nothing is bootstrapped past its last step."""
        values = self.norm.denormalize(ro.values.astype(np.float64))
        rewards = ro.rewards
        if self.cfg.reward_mode == "team":
            rewards = np.broadcast_to(rewards.mean(-1, keepdims=True), rewards.shape)
        dones = np.broadcast_to(ro.dones[..., None], rewards.shape)
        last = np.zeros(rewards.shape[1:])
        return gae(rewards, values, dones, last, self.cfg.gamma, self.cfg.gae_lambda, ro.mask)

    def critic_after_rollout(self) -> bool:
        """The bptt kernel evaluates the critic once over the finished rollout (`fill_values`)
        instead of once per step inside it."""
        return self.kernel == "bptt"

    def fill_values(self, ro: Rollout) -> None:
        """The critic's values and hidden states of a rollout collected without the critic."""
        so = bptt.SegmentedObs.build(ro.obs, self.obs_static_dims, self.critic.agent_ids, NORM_EPS, ro.mask, ro.dones)
        ro.values, ro.critic_h = bptt.critic_values(self.critic, so, self.obs_static_dims, self.cfg.chunk_length)
        ro.values = ro.values.astype(np.float32)
        ro.segmented = so

    def update(self, ro: Rollout, rng: np.random.Generator,
               overlap: Callable[[], None] | None = None) -> dict[str, float]:
        """One PPO update. `overlap`, if given, runs in this thread once the actor is updated: with
        the bptt kernel while the critic's steps still run in theirs, with the torch kernel before
        the critic's steps (the caller may hand the next rollout to its workers there)."""
        if self.kernel == "bptt":
            return self._update_bptt(ro, rng, overlap)
        return self._update_torch(ro, rng, overlap)

    def _update_torch(self, ro: Rollout, rng: np.random.Generator,
                      overlap: Callable[[], None] | None = None) -> dict[str, float]:
        """Every epoch's actor steps, then `overlap`, then every epoch's critic steps, over the
        same minibatches. Given the advantages the two networks share nothing (own losses, own
        optimisers; only the critic reads the value normaliser), so each gets the very
        arithmetic, in the very order, of the minibatch-by-minibatch interleaving it replaces."""
        cfg = self.cfg
        T, E, U = ro.rewards.shape
        adv, returns = self.advantages(ro)
        if cfg.normalize_advantages:
            adv = standardise(adv, mask=ro.mask)
        starts = chunk_starts(T, cfg.chunk_length)
        L = min(cfg.chunk_length, T)
        chunks = np.array([(e, s) for e in range(E) for s in starts], dtype=np.int64)
        n_mb = int(min(len(chunks), max(1, round(E * T / cfg.minibatch))))
        t_obs = torch.from_numpy(ro.obs)
        t_act = torch.from_numpy(ro.actions)
        t_logp = torch.from_numpy(ro.logp)
        t_val = torch.from_numpy(ro.values)
        t_adv = torch.from_numpy(adv.astype(np.float32))
        batches = []
        for _epoch in range(cfg.epochs):
            order = rng.permutation(len(chunks))
            for mb in np.array_split(order, n_mb):
                e, s = chunks[mb, 0], chunks[mb, 1]
                times = s[None, :] + np.arange(L)[:, None]  # (L, B) time index, padded past T
                valid = times < T
                times = np.minimum(times, T - 1)
                envs = np.broadcast_to(e[None, :], times.shape)
                mask_np = np.broadcast_to(valid[..., None], (L, len(mb), U)).astype(np.float32)
                if ro.mask is not None:
                    mask_np = mask_np * ro.mask[times, envs]
                rows = (e[:, None] * U + np.arange(U)[None, :]).ravel()  # agent rows of the chunks' envs
                starts_of_rows = s[:, None].repeat(U, 1).ravel()
                t_times, t_envs = torch.from_numpy(times), torch.from_numpy(np.ascontiguousarray(envs))
                batches.append({
                    "times": times, "envs": envs, "valid": valid, "mask_np": mask_np,
                    "mask": torch.from_numpy(mask_np), "rows": rows, "starts_of_rows": starts_of_rows,
                    "steps": (t_times, t_envs), "obs": t_obs[t_times, t_envs],
                })

        actor_stats: list[tuple] = []
        for b in batches:
            steps = b["steps"]
            actor_h0 = torch.from_numpy(ro.actor_h[b["starts_of_rows"], :, b["rows"]].transpose(1, 0, 2).copy())
            logits, _ = self.actor(b["obs"], actor_h0)
            logp_all = torch.log_softmax(logits, dim=-1)
            logp = logp_all.gather(-1, t_act[steps][..., None])[..., 0]
            policy_loss, pstats = clipped_surrogate_loss(logp, t_logp[steps], t_adv[steps], cfg.clip, b["mask"])
            entropy = categorical_entropy(logits, b["mask"])
            self.actor_opt.zero_grad()
            (policy_loss - cfg.entropy_coef * entropy).backward()
            actor_grad_norm = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
            self.actor_opt.step()
            actor_stats.append((policy_loss.item(), entropy.item(), float(actor_grad_norm), pstats))

        if overlap is not None:
            overlap()

        critic_stats: list[tuple] = []
        for b in batches:
            steps, mask_np, valid = b["steps"], b["mask_np"], b["valid"]
            critic_h0 = torch.from_numpy(ro.critic_h[b["starts_of_rows"], :, b["rows"]].transpose(1, 0, 2).copy())
            ret = returns[b["times"], b["envs"]]
            # MAPPO updates ValueNorm per minibatch (real steps only)
            real = valid if ro.mask is None or np.all(mask_np[valid] > 0) else mask_np > 0
            self.norm = self.norm.update(ret[real])
            target = torch.from_numpy(np.asarray(self.norm.normalize(ret), dtype=np.float32))
            values, _ = self.critic(b["obs"], critic_h0)
            critic_loss = value_loss(values, t_val[steps], target, cfg.clip, cfg.huber_delta,
                                     cfg.value_clip, b["mask"])
            self.critic_opt.zero_grad()
            (cfg.value_coef * critic_loss).backward()
            critic_grad_norm = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
            self.critic_opt.step()
            critic_stats.append((critic_loss.item(), float(critic_grad_norm)))

        acc: dict[str, float] = {}
        for (policy_loss_v, entropy_v, agn, pstats), (critic_loss_v, cgn) in zip(actor_stats, critic_stats):
            for k, v in (
                ("policy_loss", policy_loss_v),
                ("value_loss", critic_loss_v),
                ("entropy", entropy_v),
                ("actor_grad_norm", agn),
                ("critic_grad_norm", cgn),
                *pstats.items(),
            ):
                acc[k] = acc.get(k, 0.0) + v
        n = len(batches)
        out = {k: v / n for k, v in acc.items()}
        out["minibatches"] = float(n_mb)
        mean, std = self.norm.stats() if isinstance(self.norm, RunningNorm) else (0.0, 1.0)
        out["value_norm_mean"], out["value_norm_std"] = mean, std
        return out

    def _update_bptt(self, ro: Rollout, rng: np.random.Generator,
                     overlap: Callable[[], None] | None = None) -> dict[str, float]:
        """The same update as the torch kernel (same chunks, minibatches, losses and order of
        optimiser steps) through `bptt.py`: packed chunks, hand-written BPTT, segmented input.

        Given the advantages, the actor's and the critic's minibatch steps are independent (own
        losses, own optimisers; only the critic reads the value normaliser), so the critic's run
        in a second thread beside the actor's, each op on one core: deterministic, and without
        the intra-op barriers that stall a shared machine."""
        cfg = self.cfg
        T, E, U = ro.rewards.shape
        Ds = self.obs_static_dims
        if self.actor.agent_ids != self.critic.agent_ids:
            raise ValueError("the bptt kernel needs the same agent-id setting for actor and critic")
        adv, returns = self.advantages(ro)
        if cfg.normalize_advantages:
            adv = standardise(adv, mask=ro.mask)
        so = ro.segmented
        if so is None:
            so = bptt.SegmentedObs.build(ro.obs, Ds, self.actor.agent_ids, NORM_EPS, ro.mask, ro.dones)
        batches = list(self._packed_minibatches(ro, so, rng))
        t_act = torch.from_numpy(ro.actions)
        t_logp = torch.from_numpy(ro.logp)
        t_val = torch.from_numpy(ro.values)
        t_adv = torch.from_numpy(adv.astype(np.float32))
        H = cfg.hidden

        def actor_steps() -> list[dict[str, float]]:
            t0, out = time.perf_counter(), []
            for b in batches:
                steps = (b.row_times, b.row_envs, b.row_agents)
                gi = bptt.actor_gates(self.actor, b.rows, Ds)
                y = bptt.gru_stack(self.actor.gru, gi, b.actor_h0, b.counts)[-1]
                logp_all = torch.log_softmax(self.actor.head(y), dim=-1)
                logp = logp_all.gather(-1, t_act[steps][..., None])[..., 0]
                policy_loss, pstats = clipped_surrogate_loss(logp, t_logp[steps], t_adv[steps], cfg.clip, b.mask)
                entropy = masked_mean(-(logp_all.exp() * logp_all).sum(-1), b.mask)  # = categorical_entropy(logits)
                self.actor_opt.zero_grad()
                (policy_loss - cfg.entropy_coef * entropy).backward()
                actor_grad_norm = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()
                out.append({"policy_loss": policy_loss.item(), "entropy": entropy.item(),
                            "actor_grad_norm": float(actor_grad_norm), **pstats})
            seconds["actor_s"] = time.perf_counter() - t0
            return out

        def critic_steps() -> list[dict[str, float]]:
            t0, out = time.perf_counter(), []
            gc = self.critic.gru
            for b in batches:
                ret = returns[b.times, b.envs]
                self.norm = self.norm.update(ret[b.step_mask > 0])  # MAPPO updates ValueNorm per minibatch
                target = torch.from_numpy(np.asarray(self.norm.normalize(ret.reshape(len(b.times), -1)[:, b.perm]),
                                                     dtype=np.float32))
                x = bptt.critic_inputs(self.critic, b.rows, b.swarm_rows, b.col, Ds)
                Lp, N = x.shape[:2]
                gi = bptt.linear(x.reshape(Lp * N, H), gc.weight_ih_l0, gc.bias_ih_l0).reshape(Lp, N, 3 * H)
                values = self.critic.head(bptt.gru_stack(gc, gi, b.critic_h0, b.counts)[-1])[..., 0]
                steps = (b.row_times, b.row_envs, b.row_agents)
                critic_loss = value_loss(values, t_val[steps], target, cfg.clip, cfg.huber_delta, cfg.value_clip,
                                         b.mask)
                self.critic_opt.zero_grad()
                (cfg.value_coef * critic_loss).backward()
                critic_grad_norm = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.critic_opt.step()
                out.append({"value_loss": critic_loss.item(), "critic_grad_norm": float(critic_grad_norm)})
            seconds["critic_s"] = time.perf_counter() - t0
            return out

        seconds: dict[str, float] = {}

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            if cfg.update_threads > 1:
                with ThreadPoolExecutor(1) as pool:
                    critic_job = pool.submit(_one_thread, critic_steps)
                    a_stats = actor_steps()
                    torch.set_num_threads(threads)  # `overlap` runs as it would alone
                    if overlap is not None:
                        overlap()
                    c_stats = critic_job.result()
            else:
                a_stats, c_stats = actor_steps(), critic_steps()
                torch.set_num_threads(threads)
                if overlap is not None:
                    overlap()
        finally:
            torch.set_num_threads(threads)
        acc: dict[str, float] = {}
        for row in (*a_stats, *c_stats):
            for k, v in row.items():
                acc[k] = acc.get(k, 0.0) + v
        out = {k: v / max(len(batches), 1) for k, v in acc.items()}
        out["minibatches"] = float(n_minibatches(E, T, cfg))
        out |= seconds  # wall seconds of the actor's and the critic's steps (timings, not logged)
        mean, std = self.norm.stats() if isinstance(self.norm, RunningNorm) else (0.0, 1.0)
        out["value_norm_mean"], out["value_norm_std"] = mean, std
        return out

    def _packed_minibatches(self, ro: Rollout, so: bptt.SegmentedObs, rng: np.random.Generator):
        """The torch kernel's chunks and minibatch order (same rng draws), each minibatch packed:
        its rows (chunk, agent) sorted by length = last real step + 1, rows without one dropped."""
        cfg = self.cfg
        T, E, U = ro.rewards.shape
        rollout_mask = np.ones((T, E, U), dtype=np.float32) if ro.mask is None else ro.mask.astype(np.float32)
        starts = chunk_starts(T, cfg.chunk_length)
        L = min(cfg.chunk_length, T)
        chunks = np.array([(e, s) for e in range(E) for s in starts], dtype=np.int64)
        n_mb = n_minibatches(E, T, cfg)
        for _epoch in range(cfg.epochs):
            order = rng.permutation(len(chunks))
            for mb in np.array_split(order, n_mb):
                e, s = chunks[mb, 0], chunks[mb, 1]
                B = len(mb)
                times = s[None, :] + np.arange(L)[:, None]  # (L, B) time index, padded past T
                valid = times < T
                times = np.minimum(times, T - 1)
                envs = np.ascontiguousarray(np.broadcast_to(e[None, :], times.shape))
                step_mask = valid[..., None] * rollout_mask[times, envs]  # (L, B, U)
                real = step_mask.reshape(L, B * U) > 0
                length = np.where(real.any(0), L - np.argmax(real[::-1], 0), 0)
                perm = np.argsort(-length, kind="stable")
                perm = perm[length[perm] > 0]
                if len(perm) == 0:
                    continue
                Lp = int(length[perm[0]])
                col, agents = perm // U, perm % U  # each packed row's chunk (column) and agent
                times, envs, step_mask = times[:Lp], envs[:Lp], step_mask[:Lp]
                rows = e[col] * U + agents  # the packed rows' rows in the rollout
                row_times, row_envs = torch.from_numpy(times[:, col]), torch.from_numpy(envs[:, col])
                row_agents = torch.from_numpy(agents)[None, :].expand(Lp, len(perm))
                counts = [int((length[perm] > t).sum()) for t in range(Lp)]
                yield _Packed(
                    times=times, envs=envs, step_mask=step_mask, perm=perm, counts=counts,
                    row_times=row_times, row_envs=row_envs, row_agents=row_agents,
                    rows=bptt.agent_rows(so, row_times, row_envs, row_agents, counts),
                    swarm_rows=bptt.swarm_rows(so, torch.from_numpy(times), torch.from_numpy(envs)),
                    col=torch.from_numpy(col),
                    mask=torch.from_numpy(np.ascontiguousarray(step_mask.reshape(Lp, B * U)[:, perm])),
                    actor_h0=torch.from_numpy(ro.actor_h[s[col], :, rows].transpose(1, 0, 2).copy()),
                    critic_h0=torch.from_numpy(ro.critic_h[s[col], :, rows].transpose(1, 0, 2).copy()),
                )

    # -- state ----------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "value_norm": self.norm.state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        if isinstance(self.norm, RunningNorm):
            vn = state["value_norm"]
            self.norm = RunningNorm(
                float(vn["mean_acc"]), float(vn["mean_sq_acc"]), float(vn["debias"]), beta=self.cfg.value_norm_beta
            )
