"""DO-RL (§5): PPO picks each drone's direction per period, the plan selector (EPOS) its plan
inside that direction. Evaluation flies the exported numpy policy; training is the torch
learner's (`coordinator.do_rl_trainer`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.policy.numpy_policy import NumpyPolicy, PolicyRunner
from dorl_runtime.env.episodes import EpisodeResult, run_episode
from dorl_runtime.env.world import World
from dorl_runtime.logs import get_logger
from dorl_runtime.methods.evaluation import EvalRequest, MethodError, resolve_policy_path
from dorl_runtime.methods.selectors import NamedSelector, make_selector, resolve_selector

if TYPE_CHECKING:
    from dorl_runtime.coordinator.trainer import Trainer


def evaluate(req: EvalRequest) -> list[EpisodeResult]:
    path = resolve_policy_path(req.checkpoint, "do-rl")
    policy = NumpyPolicy.load(path)
    if policy.meta.get("method", "do-rl") != "do-rl":
        raise MethodError(f"{path} is a {policy.meta.get('method')!r} policy, not a do-rl one")
    cfg = req.eval_cfg()
    world = World(cfg, req.values, make_selector(req.selector, cfg))
    policy.check_fits(world.obs_dim, world.U)
    trained = policy.meta.get("env", {}).get("selector")
    if trained and trained != resolve_selector(req.selector):
        get_logger("evaluate").warning("selector differs from training", trained=trained, now=resolve_selector(req.selector))
    return [run_episode(world, "policy", seed=s, policy=PolicyRunner(policy, world.U)) for s in req.seeds]


def build_trainer(
    scenario: ScenarioConfig,
    learner: LearnerConfig,
    values: np.ndarray,
    out_dir: str | Path | None = None,
    selector: str = "auto",
    resume: bool = False,
    tensorboard: bool = True,
) -> Trainer:
    """`dorl train --method do-rl`: the DO-RL trainer with plans chosen by the named selector."""
    # torch: ~2 s of import, paid only when training
    from dorl_runtime.coordinator.do_rl_trainer import build_do_rl_trainer

    return build_do_rl_trainer(scenario, learner, values, NamedSelector.of(selector), out_dir, resume, tensorboard)
