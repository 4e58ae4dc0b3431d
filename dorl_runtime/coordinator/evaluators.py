"""Flying an exported numpy policy greedily (most likely action) over a vectorised world: the
trainer's periodic evaluations, and MAPPO's episodes for `dorl evaluate --method mappo`.

The policy flown is the very object a drone runs (`NumpyPolicy`), so this module stays free of
torch: evaluating a shipped policy must not pay for the learner's import.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.env.episodes import EpisodeResult, summarise, summarise_means
from dorl_runtime.env.vecenv import TimeslotVecEnv, WorldVecEnv


class PolicyEvaluator:
    """Flies a numpy policy greedily for episodes with seeds 0..n−1 of a (usually eval-split)
    `WorldVecEnv`; the same numbers `dorl evaluate --seeds n` prints for that policy."""

    def __init__(self, env: WorldVecEnv, episodes: int) -> None:
        self.env, self.episodes = env, episodes

    def run(self, policy: NumpyPolicy) -> list[dict[str, float]]:
        U = self.env.n_agents
        policy.check_fits(self.env.obs_dim, U)
        out: list[dict[str, float]] = []
        for lo in range(0, self.episodes, self.env.num_envs):
            seeds = list(range(lo, min(lo + self.env.num_envs, self.episodes)))
            if self.env.runs_episodes:  # whole episodes in the workers: the same actions, row for row
                self.env.start_episodes(policy, seeds, sample=False)
                last = self.env.finish_episodes().infos[-1]
                out.extend(info["episode"] for info in last)
                continue
            obs = self.env.reset(seeds)
            E = len(seeds)
            state = policy.initial_state(E * U)
            ids = np.tile(np.arange(U), E)
            infos: list[dict[str, Any]] = [{} for _ in seeds]
            for _ in range(self.env.horizon):
                actions, _, state = policy.act(obs.reshape(E * U, -1), state, None, ids)
                res = self.env.step(actions.reshape(E, U))
                obs = res.obs
                for e, info in enumerate(res.infos):
                    if "episode" in info:
                        infos[e] = info["episode"]
            out.extend(infos)
        return out

    def __call__(self, policy: NumpyPolicy) -> dict[str, dict[str, float]]:
        return summarise_means(self.run(policy))

    def close(self) -> None:
        self.env.close()


def run_timeslot_policy(env: TimeslotVecEnv, policy: NumpyPolicy, seeds: Sequence[int]) -> list[EpisodeResult]:
    """Fly `policy` greedily on the timeslot worlds for one episode per seed; an EpisodeResult
    per seed."""
    U = env.n_agents
    policy.check_fits(env.obs_dim, U)
    out: list[EpisodeResult] = []
    seeds = list(seeds)
    for lo in range(0, len(seeds), env.num_envs):
        batch = seeds[lo : lo + env.num_envs]
        obs = env.reset(batch)
        E = len(batch)
        state = policy.initial_state(E * U)
        ids = np.tile(np.arange(U), E)
        got: list[tuple] = [()] * E
        for _ in range(env.horizon):
            actions, _, state = policy.act(obs.reshape(E * U, -1), state, None, ids)
            res = env.step(actions.reshape(E, U))
            obs = res.obs
            for e, info in enumerate(env.last_infos):
                if "outcomes" in info:
                    got[e] = info["outcomes"]
        out.extend(EpisodeResult("mappo", int(s), o) for s, o in zip(batch, got))
    return out


class MappoEvaluator:
    """The MAPPO trainer's periodic evaluation: seeds 0..n−1 of the evaluation split."""

    def __init__(self, env: TimeslotVecEnv, episodes: int) -> None:
        self.env, self.episodes = env, episodes

    def __call__(self, policy: NumpyPolicy) -> dict[str, dict[str, float]]:
        return summarise(run_timeslot_policy(self.env, policy, range(self.episodes)))

    def close(self) -> None:
        self.env.close()
