"""The PPO algorithm: the shared actor, the centralised critic, their optimisers and the update.

`PPOLearner.update(rollout, rng)` is one MAPPO update: GAE on the rollout (values
de-normalised), then `epochs` passes over minibatches of H joint transitions — recurrent chunks
of `chunk_length` steps started from the hidden states stored in the rollout — with the clipped
surrogate and entropy for the actor and the clipped (Huber) value loss on normalised targets for
the critic, each network with its own Adam and gradient clipping. All randomness comes from the
`rng` passed in, so an update is a pure function of (state, rollout, rng).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dorl_runtime.coordinator.critic import CentralCritic
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.policy import RecurrentActor
from dorl_runtime.coordinator.ppo import (
    IdentityNorm,
    RunningNorm,
    categorical_entropy,
    clipped_surrogate_loss,
    gae,
    standardise,
    value_loss,
)
from dorl_runtime.coordinator.rollout import Rollout


def chunk_starts(T: int, length: int) -> np.ndarray:
    return np.arange(0, T, min(length, T))


class PPOLearner:
    def __init__(self, cfg: LearnerConfig, obs_dim: int, n_agents: int, n_actions: int) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)  # network init is the only torch randomness
        ids = n_agents if cfg.agent_id else 0
        self.actor = RecurrentActor(obs_dim, n_actions, cfg.hidden, cfg.layers, cfg.feature_norm, ids, cfg.head_gain)
        self.critic = CentralCritic(obs_dim, n_agents, cfg.hidden, cfg.layers, cfg.feature_norm, ids)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, eps=cfg.adam_eps, weight_decay=cfg.weight_decay)
        self.critic_opt = torch.optim.Adam(
            self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.adam_eps, weight_decay=cfg.weight_decay
        )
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
        return gae(rewards, values, dones, last, self.cfg.gamma, self.cfg.gae_lambda)

    def update(self, ro: Rollout, rng: np.random.Generator) -> dict[str, float]:
        cfg = self.cfg
        T, E, U = ro.rewards.shape
        adv, returns = self.advantages(ro)
        if cfg.normalize_advantages:
            adv = standardise(adv)
        starts = chunk_starts(T, cfg.chunk_length)
        L = min(cfg.chunk_length, T)
        chunks = np.array([(e, s) for e in range(E) for s in starts], dtype=np.int64)
        n_mb = int(min(len(chunks), max(1, round(E * T / cfg.minibatch))))
        t_obs = torch.from_numpy(ro.obs)
        t_act = torch.from_numpy(ro.actions)
        t_logp = torch.from_numpy(ro.logp)
        t_val = torch.from_numpy(ro.values)
        t_adv = torch.from_numpy(adv.astype(np.float32))
        acc: dict[str, float] = {}
        n = 0
        for _epoch in range(cfg.epochs):
            order = rng.permutation(len(chunks))
            for mb in np.array_split(order, n_mb):
                e, s = chunks[mb, 0], chunks[mb, 1]
                tt = s[None, :] + np.arange(L)[:, None]  # (L, B) time index, padded past T
                valid = tt < T
                tt = np.minimum(tt, T - 1)
                ee = np.broadcast_to(e[None, :], tt.shape)
                mask = torch.from_numpy(np.broadcast_to(valid[..., None], (L, len(mb), U)).astype(np.float32))
                rows = (e[:, None] * U + np.arange(U)[None, :]).ravel()  # agent rows of the chunks' envs
                ha0 = torch.from_numpy(ro.actor_h[s[:, None].repeat(U, 1).ravel(), :, rows].transpose(1, 0, 2).copy())
                hc0 = torch.from_numpy(ro.critic_h[s[:, None].repeat(U, 1).ravel(), :, rows].transpose(1, 0, 2).copy())
                ti, ei = torch.from_numpy(tt), torch.from_numpy(np.ascontiguousarray(ee))
                obs = t_obs[ti, ei]
                ret = returns[tt, ee]
                self.norm = self.norm.update(ret[valid])  # MAPPO updates ValueNorm per minibatch
                target = torch.from_numpy(np.asarray(self.norm.normalize(ret), dtype=np.float32))

                logits, _ = self.actor(obs, ha0)
                logp_all = torch.log_softmax(logits, dim=-1)
                logp = logp_all.gather(-1, t_act[ti, ei][..., None])[..., 0]
                pl, pstats = clipped_surrogate_loss(logp, t_logp[ti, ei], t_adv[ti, ei], cfg.clip, mask)
                ent = categorical_entropy(logits, mask)
                self.actor_opt.zero_grad()
                (pl - cfg.entropy_coef * ent).backward()
                agn = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.max_grad_norm)
                self.actor_opt.step()

                values, _ = self.critic(obs, hc0)
                vl = value_loss(values, t_val[ti, ei], target, cfg.clip, cfg.huber_delta, cfg.value_clip, mask)
                self.critic_opt.zero_grad()
                (cfg.value_coef * vl).backward()
                cgn = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.max_grad_norm)
                self.critic_opt.step()

                for k, v in (
                    ("policy_loss", pl.item()),
                    ("value_loss", vl.item()),
                    ("entropy", ent.item()),
                    ("actor_grad_norm", float(agn)),
                    ("critic_grad_norm", float(cgn)),
                    *pstats.items(),
                ):
                    acc[k] = acc.get(k, 0.0) + v
                n += 1
        out = {k: v / n for k, v in acc.items()}
        out["minibatches"] = float(n_mb)
        mean, std = self.norm.stats() if isinstance(self.norm, RunningNorm) else (0.0, 1.0)
        out["value_norm_mean"], out["value_norm_std"] = mean, std
        return out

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
