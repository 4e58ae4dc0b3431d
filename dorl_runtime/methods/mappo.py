"""MAPPO (§6.2): PPO per minute on the timeslot world. Evaluation flies the exported numpy
policy on `env.vecenv.TimeslotVecEnv`; training is the torch learner's (`coordinator.mappo_trainer`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.evaluators import run_timeslot_policy
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.policy.numpy_policy import NumpyPolicy
from dorl_runtime.env.episodes import EpisodeResult
from dorl_runtime.env.vecenv import TimeslotVecEnv
from dorl_runtime.methods.evaluation import EvalRequest, MethodError, resolve_policy_path

if TYPE_CHECKING:
    from dorl_runtime.coordinator.trainer import Trainer


def evaluate(req: EvalRequest) -> list[EpisodeResult]:
    path = resolve_policy_path(req.checkpoint, "mappo")
    policy = NumpyPolicy.load(path)
    if policy.meta.get("method") != "mappo":
        raise MethodError(f"{path} is a {policy.meta.get('method', 'do-rl')!r} policy, not a mappo one")
    env = TimeslotVecEnv(req.eval_cfg(), req.values, max(1, min(8, len(req.seeds))))
    return run_timeslot_policy(env, policy, req.seeds)


def build_trainer(
    scenario: ScenarioConfig,
    learner: LearnerConfig,
    values: np.ndarray,
    out_dir: str | Path | None = None,
    selector: str = "auto",
    resume: bool = False,
    tensorboard: bool = True,
) -> Trainer:
    """`dorl train --method mappo`. `selector` is taken so every method trains through one
    signature, and unused: MAPPO flies its own trajectories, no plan selection."""
    # torch: ~2 s of import, paid only when training
    from dorl_runtime.coordinator.mappo_trainer import build_mappo_trainer

    return build_mappo_trainer(scenario, learner, values, out_dir, resume, tensorboard)
