"""The MAPPO baseline (§6.2): PPO at the timeslot level on the minute-by-minute `TimeslotWorld`.

Each minute every drone hovers-and-senses or moves to a neighbouring cell (9 actions); at a
period's end the trajectories are flown as plans through the period-level `World`, so the
reward r_u = Eff + Acc − E_u, the prediction, the target and every metric are DO-RL's. The same
learner (shared GRU actor, centralised critic, GAE, value normalisation) and the same trainer
train it.

**Fixed horizon.** The trainer needs every episode to last `horizon` steps, but a timeslot period
ends as soon as every drone has headed home, which can be before minute S. `TimeslotVecEnv`
pads each period to exactly S minute-steps: after a period ended early the remaining minutes of
that slot are no-op steps — the actions are ignored, the reward is 0, the observation is the
next period's first one. So an episode is always T·S steps (240 on the basic scenario). The
padded steps are masked (`VecStep.valid`): they count for nothing in the policy, value and
entropy losses, the advantage standardisation and the value normaliser, and GAE passes over
them (`ppo.gae`: the last real minute of a period bootstraps from the next period's first one,
discounted by γ^(k+1) over its k padded minutes). Rewards arrive at the period's real last
minute, so the discount γ applies per minute (γ^30 ≈ 0.21 over a 30-minute period with the
paper's γ = 0.95).

**Training speed.** `build_mappo_trainer` resolves `learner.recurrent_kernel = auto` to the
`bptt` kernel (coordinator/bptt.py): the same update, computed with packed chunks (no work on
padded minutes), a hand-written backward through time and the period observation's projection
done once per period (`obs_static_dims`: its first 199 columns are constant over a period).

Evaluation flies the exported numpy actor greedily (most likely action), exactly like DO-RL's,
on the evaluation split; `dorl evaluate --method mappo` without `--checkpoint` uses
`checkpoints/mappo.npz` shipped with the package (trained by `dorl train --method mappo`).

This module imports torch only when training: registering the method must not slow the CLI.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.methods import (
    EvalMethod,
    EvalRequest,
    MethodError,
    register_eval_method,
    register_train_method,
    resolve_policy_path,
)
from dorl_runtime.coordinator.numpy_policy import NumpyPolicy
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.timeslot import TimeslotWorld

OBSERVATION_LAYOUT = (
    "DO-RL's period observation (station one-hot M, battery left 1, own last plan N, others' "
    "aggregate N, predicted requirement N, time of day 2) + current cell one-hot (N) + "
    "minute / S (1) + energy spent / battery (1)"
)


class _Slot:
    """One TimeslotWorld padded to S minute-steps per period."""

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray) -> None:
        self.world = TimeslotWorld(cfg, values)
        self.S = self.world.S
        self.outcomes: list = []
        self.minute = 0  # minute-steps taken in the current slot of S
        self.padding = False  # the current period ended early; the rest of the slot is no-ops
        self.padded_steps = 0
        self.obs: np.ndarray | None = None

    def reset(self, seed: int) -> np.ndarray:
        self.world.reset(seed=int(seed))
        self.outcomes, self.minute, self.padding, self.padded_steps = [], 0, False, 0
        self.obs = self.world.observations()
        return self.obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict[str, Any], bool]:
        """(obs, rewards, done, info, real): real is False for a no-op padded step."""
        U = self.world.U
        rewards = np.zeros(U)
        real = not (self.padding or self.world.done)
        if not real:
            self.padded_steps += 1
        else:
            rewards, out = self.world.step(actions)
            if out is not None:
                self.outcomes.append(out)
                self.padding = True
            if not self.world.done:
                self.obs = self.world.observations()
        self.minute += 1
        if self.minute == self.S:
            if not self.padding and not self.world.done:  # cannot happen: a period ends by minute S
                raise RuntimeError("a timeslot period outlasted its S minutes")
            self.minute, self.padding = 0, False
        info: dict[str, Any] = {}
        done = self.world.done and self.minute == 0
        if done:
            res = EpisodeResult("mappo", 0, tuple(self.outcomes))
            info = {"episode": res.mean_metrics(), "start": int(self.world.world.start),
                    "outcomes": tuple(self.outcomes), "padded_steps": self.padded_steps}
        assert self.obs is not None
        return self.obs, rewards, done, info, real


class TimeslotVecEnv:
    """E timeslot worlds as one `VecMultiAgentEnv` (rollout.py), each episode T·S minute-steps."""

    def __init__(self, cfg: ScenarioConfig, values: np.ndarray, n_envs: int) -> None:
        self.cfg = cfg
        self._slots = [_Slot(cfg, values) for _ in range(n_envs)]
        probe = self._slots[0].world
        self.num_envs = n_envs
        self.n_agents = probe.U
        self.obs_dim = probe.obs_dim
        self.n_actions = N_ACTIONS
        self.horizon = cfg.periods * probe.S
        # DO-RL's period observation leads each minute's observation and is constant over a period
        self.obs_static_dims = probe.world.obs_dim
        self._active = 0

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        if not 1 <= len(seeds) <= self.num_envs:
            raise ValueError(f"reset needs 1..{self.num_envs} seeds, got {len(seeds)}")
        self._active = len(seeds)
        return np.stack([s.reset(x) for s, x in zip(self._slots, seeds)]).astype(np.float32)

    def step(self, actions: np.ndarray):
        from dorl_runtime.coordinator.vecenv import VecStep

        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (self._active, self.n_agents):
            raise ValueError(f"need actions of shape ({self._active}, {self.n_agents}), got {actions.shape}")
        res = [s.step(a) for s, a in zip(self._slots, actions)]
        infos = []
        for r in res:  # the trainer logs "episode" metrics; outcomes stay out of its rows
            infos.append({k: v for k, v in r[3].items() if k != "outcomes"})
        self.last_infos = [r[3] for r in res]
        return VecStep(
            obs=np.stack([r[0] for r in res]).astype(np.float32),
            rewards=np.stack([r[1] for r in res]).astype(np.float64),
            dones=np.array([r[2] for r in res], dtype=bool),
            infos=infos,
            valid=np.array([r[4] for r in res], dtype=bool),
        )

    def describe(self) -> dict[str, Any]:
        return {
            "env": "mappo-timeslot",
            "scenario": self.cfg.model_dump(mode="json", exclude_computed_fields=True),
            "padding": "each period padded to S minute-steps (no-op, reward 0)",
        }

    def close(self) -> None:
        pass


def run_policy(env: TimeslotVecEnv, policy: NumpyPolicy, seeds: Sequence[int]) -> list[EpisodeResult]:
    """Fly `policy` greedily for one episode per seed; an EpisodeResult per seed."""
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
    """The trainer's periodic evaluation: seeds 0..n−1 of the evaluation split."""

    def __init__(self, env: TimeslotVecEnv, episodes: int) -> None:
        self.env, self.episodes = env, episodes

    def __call__(self, policy: NumpyPolicy) -> dict[str, dict[str, float]]:
        from dorl_runtime.env.episodes import summarise

        return summarise(run_policy(self.env, policy, range(self.episodes)))

    def close(self) -> None:
        self.env.close()


def policy_meta(cfg: ScenarioConfig) -> dict[str, Any]:
    from dorl_runtime.coordinator.do_rl import policy_meta as scenario_meta

    return scenario_meta(cfg, method="mappo", observation=OBSERVATION_LAYOUT)


def build_mappo_trainer(
    scenario: ScenarioConfig,
    learner: Any,
    values: np.ndarray,
    out_dir: str | Path | None = None,
    selector: str = "auto",
    resume: bool = False,
    tensorboard: bool = True,
):
    """A Trainer for MAPPO: training episodes from the train split, evaluations on the eval
    split. `selector` is accepted for the registry's signature and unused (MAPPO flies its own
    trajectories; no plan selection)."""
    from dorl_runtime.coordinator.trainer import Trainer

    if learner.recurrent_kernel == "auto":  # MAPPO's 240-step episodes train faster with bptt
        learner = learner.model_copy(update={"recurrent_kernel": "bptt"})
    train_cfg = scenario.model_copy(update={"split": "train"})
    eval_cfg = scenario.model_copy(update={"split": "eval"})
    env = TimeslotVecEnv(train_cfg, values, learner.envs)
    evaluator = None
    if learner.eval_interval:
        evaluator = MappoEvaluator(TimeslotVecEnv(eval_cfg, values, min(learner.eval_episodes, learner.envs)),
                                   learner.eval_episodes)
    meta = policy_meta(scenario)
    if resume:
        trainer = Trainer.resume(env, learner, out_dir, evaluator, meta, tensorboard)
    else:
        trainer = Trainer(env, learner, out_dir, evaluator, meta, tensorboard)
    return trainer


def _mappo(req: EvalRequest) -> list[EpisodeResult]:
    path = resolve_policy_path(req.checkpoint, "mappo")
    policy = NumpyPolicy.load(path)
    if policy.meta.get("method") != "mappo":
        raise MethodError(f"{path} is a {policy.meta.get('method', 'do-rl')!r} policy, not a mappo one")
    cfg = req.cfg.model_copy(update={"split": "eval"})
    env = TimeslotVecEnv(cfg, req.values, max(1, min(8, len(req.seeds))))
    return run_policy(env, policy, req.seeds)


register_eval_method(EvalMethod("mappo", _mappo, "PPO per minute on the timeslot world (§6.2)", uses_checkpoint=True))
register_train_method("mappo", build_mappo_trainer)
