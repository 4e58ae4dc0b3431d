"""DO-RL put together (§5, SPEC §4): PPO picks each drone's direction per period, the plan
selector (EPOS) picks its plan inside that direction's group, the reward is Eff + Acc − E_u.

`build_do_rl_trainer` wires the period-level worlds of the training split into the generic
trainer, with an evaluator (`evaluators.PolicyEvaluator`) that flies the exported numpy policy —
the very object a drone would run — on the evaluation split.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.evaluators import PolicyEvaluator
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.trainer import Trainer
from dorl_runtime.env.vecenv import SelectorFactory, WorldVecEnv

OBSERVATION_LAYOUT = (
    "station one-hot (M), battery left (1), own last plan per cell / S (N), "
    "others' aggregate per cell / S (N), predicted requirement per cell / max (N), "
    "time of day sin, cos (2)"
)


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
    selector: SelectorFactory,
    out_dir: str | Path | None = None,
    resume: bool = False,
    tensorboard: bool = True,
) -> Trainer:
    """A Trainer for DO-RL on `values` (a testbed's V): training episodes from the train split,
    evaluations on the eval split, plans chosen by `selector` (`methods.selectors`). The caller
    closes it (`trainer.close()`)."""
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
