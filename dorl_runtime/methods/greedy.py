"""Greedy (§6.2): each drone alone flies to its best predicted cell; nothing to learn."""

from __future__ import annotations

from dorl_runtime.env.episodes import EpisodeResult, run_episode
from dorl_runtime.env.world import World
from dorl_runtime.methods.evaluation import EvalRequest


def evaluate(req: EvalRequest) -> list[EpisodeResult]:
    world = World(req.eval_cfg(), req.values)
    return [run_episode(world, "greedy", seed=s) for s in req.seeds]
