"""DO-RL put together (§5, SPEC §4): PPO picks each drone's direction per period, the plan
selector (EPOS) picks its plan inside that direction's group, the reward is Eff + Acc − E_u.

`build_do_rl_trainer` wires the period-level worlds of the training split into the generic
trainer, with an evaluator that flies the exported numpy policy — the very object a drone would
run — on the evaluation split.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.numpy_policy import NumpyPolicy
from dorl_runtime.coordinator.vecenv import WorldVecEnv
from dorl_runtime.coordinator.trainer import Trainer
from dorl_runtime.env.metrics import METRIC_NAMES

OBSERVATION_LAYOUT = (
    "station one-hot (M), battery left (1), own last plan per cell / S (N), "
    "others' aggregate per cell / S (N), predicted requirement per cell / max (N), "
    "time of day sin, cos (2)"
)


def summarise_metrics(per_episode: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and population std over episodes of each metric's episode mean (as env.episodes)."""
    return {
        m: {"mean": float(np.mean([e[m] for e in per_episode])), "std": float(np.std([e[m] for e in per_episode]))}
        for m in METRIC_NAMES
    }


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
        return summarise_metrics(self.run(policy))

    def close(self) -> None:
        self.env.close()


def policy_meta(
    cfg: ScenarioConfig, method: str = "do-rl", observation: tuple = OBSERVATION_LAYOUT
) -> dict[str, Any]:
    """What a policy file records about the scenario it was trained for (checked on load)."""
    return {
        "method": method,
        "observation": observation,
        "scenario": {
            "grid": f"{cfg.grid.rows}x{cfg.grid.cols}",
            "stations": cfg.stations,
            "drones": cfg.drones,
            "periods": cfg.periods,
            "timeslots": cfg.timeslots,
            "testbed": cfg.testbed,
        },
    }


def build_do_rl_trainer(
    scenario: ScenarioConfig,
    learner: LearnerConfig,
    values: np.ndarray,
    out_dir: str | Path | None = None,
    selector: str = "auto",
    resume: bool = False,
    tensorboard: bool = True,
) -> Trainer:
    """A Trainer for DO-RL on `values` (a testbed's V): training episodes from the train split,
    evaluations on the eval split. The caller closes it (`trainer.close()`)."""
    train_cfg = scenario.model_copy(update={"split": "train"})
    eval_cfg = scenario.model_copy(update={"split": "eval"})
    env = WorldVecEnv(train_cfg, values, learner.envs, selector, learner.workers)
    evaluator = None
    try:
        if learner.eval_interval:
            # the evaluation worlds get their own workers: they sleep while training runs and the
            # training workers sleep while an evaluation runs, so the two never compete for cores
            eval_env = WorldVecEnv(eval_cfg, values, min(learner.eval_episodes, learner.envs), selector, learner.workers)
            evaluator = PolicyEvaluator(eval_env, learner.eval_episodes)
        meta = policy_meta(scenario)
        if resume:
            trainer = Trainer.resume(env, learner, out_dir, evaluator, meta, tensorboard)
        else:
            trainer = Trainer(env, learner, out_dir, evaluator, meta, tensorboard)
    except BaseException:
        env.close()
        raise
    trainer.closers.append(evaluator.close if evaluator else (lambda: None))
    return trainer
