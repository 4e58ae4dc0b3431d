"""The centralised critic (CTDE): a value per drone from the joint observation of the swarm.

Training may use everything; only the actor flies. The critic of drone u reads the joint
observation (all U observations side by side) and u's own observation, so it can tell drones
apart: rewards r_u = Eff + Acc − E_u share the team's Eff and Acc and differ in u's energy.

The joint part is projected once per swarm step and shared by the U drones of that step, the
own part per drone; both feed tanh → the stacked GRU (2 × 64, as the actor) → one value. Doing
the wide joint projection once per step instead of once per drone keeps a 16-drone critic as
cheap to train as the actor.
"""

from __future__ import annotations

import torch
from torch import nn

from dorl_runtime.coordinator.policy import NORM_EPS, init_gru, init_linear, with_agent_ids


class CentralCritic(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        n_agents: int,
        hidden: int = 64,
        layers: int = 2,
        feature_norm: bool = True,
        agent_ids: int = 0,
    ) -> None:
        super().__init__()
        self.obs_dim, self.n_agents, self.hidden, self.layers, self.agent_ids = obs_dim, n_agents, hidden, layers, agent_ids
        own_dim, joint_dim = obs_dim + agent_ids, obs_dim * n_agents
        self.own_norm = nn.LayerNorm(own_dim, eps=NORM_EPS) if feature_norm else None
        self.joint_norm = nn.LayerNorm(joint_dim, eps=NORM_EPS) if feature_norm else None
        self.own = nn.Linear(own_dim, hidden)
        self.joint = nn.Linear(joint_dim, hidden, bias=False)
        self.gru = nn.GRU(hidden, hidden, layers)
        self.head = nn.Linear(hidden, 1)
        gain = nn.init.calculate_gain("tanh")
        init_linear(self.own, gain)
        nn.init.orthogonal_(self.joint.weight, gain=gain)
        init_gru(self.gru)
        init_linear(self.head, 1.0)

    def initial_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(self.layers, batch, self.hidden)

    def forward(self, obs: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (L, B, U, D) and state (layers, B·U, hidden) → values (L, B, U) (normalised
        scale when value normalisation is on) and the state after the L steps."""
        L, B, U, D = obs.shape
        if U != self.n_agents:
            raise ValueError(f"the critic was built for {self.n_agents} drones, got {U}")
        own = with_agent_ids(obs, self.agent_ids)
        joint = obs.reshape(L, B, U * D)
        if self.own_norm is not None:
            own, joint = self.own_norm(own), self.joint_norm(joint)
        x = torch.tanh(self.own(own) + self.joint(joint)[:, :, None, :])
        y, state = self.gru(x.reshape(L, B * U, self.hidden), state)
        return self.head(y).reshape(L, B, U), state
