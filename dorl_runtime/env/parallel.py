"""The period-level environment as a PettingZoo `ParallelEnv`, one agent per drone.

Each step is one period: every drone gives a flying direction (Discrete(9)); the plan selector
chooses one plan per drone within that direction's group; the plans are flown against the true
V. The selector is the caller's: EPOS (`EposSelector.from_config(cfg.epos)`) is the real one,
and it is handed in because `epos` builds on `env`, never the other way round. Rewards are
r_u = Eff + Acc − E_u against the prediction V̂; `infos[agent]` carries every
metric of the period (against the true V). An episode is `periods` consecutive periods of the
configured split (train: the first 80 % of the testbed, eval: the last 20 %); it ends by
truncation after the last period.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.selection import PlanSelector
from dorl_runtime.env.world import PeriodOutcome, World


class DroneSensingEnv(ParallelEnv):
    metadata = {"name": "dorl_drone_sensing_v0", "render_modes": []}

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray, selector: PlanSelector) -> None:
        self.world = World(cfg, values, selector)
        self.possible_agents = [f"drone_{u}" for u in range(cfg.drones)]
        self.agents: list[str] = []
        self.last_outcome: PeriodOutcome | None = None
        self._obs_space = spaces.Box(low=-1.0, high=np.inf, shape=(self.world.obs_dim,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(N_ACTIONS)

    def _obs_dict(self) -> dict[str, np.ndarray]:
        obs = self.world.observations()
        return {a: obs[u] for u, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        start = (options or {}).get("start")
        self.world.reset(seed=seed, start=start)
        self.agents = list(self.possible_agents)
        self.last_outcome = None
        infos = {a: {"period": self.world.period} for a in self.agents}
        return self._obs_dict(), infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [a for a in self.possible_agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing[:3]}{'...' if len(missing) > 3 else ''}")
        acts = np.array([int(actions[a]) for a in self.possible_agents])
        out = self.world.step(acts)
        self.last_outcome = out
        done = self.world.done
        info_common = {"period": out.period, **out.metrics.as_dict(), **out.selection}
        obs = self._obs_dict()
        rewards = {a: float(out.rewards[u]) for u, a in enumerate(self.possible_agents)}
        infos = {
            a: {**info_common, "energy_u": float(out.energy[u]), "station": int(out.dest[u])}
            for u, a in enumerate(self.possible_agents)
        }
        terms = {a: False for a in self.possible_agents}
        truncs = {a: done for a in self.possible_agents}
        if done:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None
