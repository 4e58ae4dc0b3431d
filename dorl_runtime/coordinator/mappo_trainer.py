"""The MAPPO baseline (§6.2): PPO at the timeslot level on the minute-by-minute `TimeslotWorld`.

Each minute every drone hovers-and-senses or moves to a neighbouring cell (9 actions); at a
period's end the trajectories are flown as plans through the period-level `World`, so the
reward r_u = Eff + Acc − E_u, the prediction, the target and every metric are DO-RL's. The same
learner (shared GRU actor, centralised critic, GAE, value normalisation) and the same trainer
train it; its worlds are `env.vecenv.TimeslotVecEnv`.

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
done once per period (`obs_static_dims`: its first 199 columns are constant over a period). Its
rollouts take the actor's hidden states and log π_old from the numpy policy that acts (no torch
actor step per minute) and the critic's values from one pass after the rollout.

Evaluation flies the exported numpy actor greedily (most likely action), exactly like DO-RL's,
on the evaluation split (`evaluators.MappoEvaluator`); `dorl evaluate --method mappo` without
`--checkpoint` uses `methods/checkpoints/mappo.npz` shipped with the package (trained by
`dorl train --method mappo`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.do_rl_trainer import policy_meta as scenario_meta
from dorl_runtime.coordinator.evaluators import MappoEvaluator
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.trainer import Trainer
from dorl_runtime.env.vecenv import TimeslotVecEnv

OBSERVATION_LAYOUT = (
    "DO-RL's period observation (station one-hot M, battery left 1, own last plan N, others' "
    "aggregate N, predicted requirement N, time of day 2) + current cell one-hot (N) + "
    "minute / S (1) + energy spent / battery (1)"
)


def policy_meta(cfg: ScenarioConfig) -> dict[str, Any]:
    return scenario_meta(cfg, method="mappo", observation=OBSERVATION_LAYOUT)


def build_mappo_trainer(
    scenario: ScenarioConfig,
    learner: LearnerConfig,
    values: np.ndarray,
    out_dir: str | Path | None = None,
    resume: bool = False,
    tensorboard: bool = True,
) -> Trainer:
    """A Trainer for MAPPO: training episodes from the train split, evaluations on the eval
    split (no plan selector: MAPPO flies its own trajectories)."""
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
