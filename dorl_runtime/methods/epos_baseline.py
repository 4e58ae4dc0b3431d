"""EPOS (§6.2): random directions and destination stations, plans chosen by EPOS; no learning."""

from __future__ import annotations

from dorl_runtime.env.episodes import EpisodeResult, run_episode
from dorl_runtime.env.world import World
from dorl_runtime.methods.evaluation import EvalRequest, MethodError
from dorl_runtime.methods.selectors import make_selector, resolve_selector


def evaluate(req: EvalRequest) -> list[EpisodeResult]:
    if resolve_selector(req.selector) != "epos":
        raise MethodError("the epos method needs the EPOS selector (dorl_runtime.epos.selector)")
    cfg = req.eval_cfg()
    world = World(cfg, req.values, make_selector("epos", cfg), random_destinations=True)
    return [run_episode(world, "random-directions", seed=s) for s in req.seeds]
