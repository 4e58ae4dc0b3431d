"""The shared actor in torch, for training: layer norm → stacked GRU (2 × 64) → 9 logits.

All drones share one actor (parameter sharing, as MAPPO); a drone's own observation — and,
optionally, its one-hot id — is its input. The hidden state carries what a drone saw in
earlier periods of the episode. `export_policy` turns the trained actor into the plain named
arrays of `NumpyPolicy`, the thing an agent process runs without torch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from dorl_runtime.policy.numpy_policy import NumpyPolicy

NORM_EPS = 1e-5


def with_agent_ids(obs: torch.Tensor, n_ids: int) -> torch.Tensor:
    """Append one-hot drone ids to (..., U, D) observations (nothing when n_ids = 0)."""
    if n_ids == 0:
        return obs
    U = obs.shape[-2]
    eye = torch.eye(n_ids, dtype=obs.dtype)[:U]
    return torch.cat([obs, eye.expand(*obs.shape[:-1], n_ids)], dim=-1)


def init_gru(gru: nn.GRU) -> None:
    """Orthogonal weights, zero biases (MAPPO's recurrent layer init)."""
    for name, p in gru.named_parameters():
        if "weight" in name:
            nn.init.orthogonal_(p)
        else:
            nn.init.zeros_(p)


def init_linear(layer: nn.Linear, gain: float) -> None:
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)


class RecurrentActor(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        n_actions: int = 9,
        hidden: int = 64,
        layers: int = 2,
        feature_norm: bool = True,
        agent_ids: int = 0,
        head_gain: float = 0.01,
    ) -> None:
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden, self.layers = obs_dim, n_actions, hidden, layers
        self.agent_ids = agent_ids
        in_dim = obs_dim + agent_ids
        self.norm = nn.LayerNorm(in_dim, eps=NORM_EPS) if feature_norm else None
        self.gru = nn.GRU(in_dim, hidden, layers)
        self.head = nn.Linear(hidden, n_actions)
        init_gru(self.gru)
        # a small head gain starts every drone near the uniform policy (MAPPO gain 0.01)
        init_linear(self.head, head_gain)

    def initial_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(self.layers, batch, self.hidden)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (L, B, U, D) — L steps of B episodes of U drones — and state (layers, B·U, hidden)
        → logits (L, B, U, n_actions) and the state after the L steps."""
        L, B, U, _ = obs.shape
        x = with_agent_ids(obs, self.agent_ids)
        if self.norm is not None:
            x = self.norm(x)
        y, state = self.gru(x.reshape(L, B * U, -1), state)
        return self.head(y).reshape(L, B, U, self.n_actions), state


def export_policy(actor: RecurrentActor, meta: dict[str, Any] | None = None) -> NumpyPolicy:
    """The actor's parameters as float32 numpy arrays under their state-dict names + metadata."""
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in actor.state_dict().items()}
    info = {
        "obs_dim": actor.obs_dim,
        "n_actions": actor.n_actions,
        "hidden": actor.hidden,
        "layers": actor.layers,
        "feature_norm": actor.norm is not None,
        "norm_eps": NORM_EPS,
        "agent_ids": actor.agent_ids,
        **(meta or {}),
    }
    return NumpyPolicy(arrays, info)
