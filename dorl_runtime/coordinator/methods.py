"""The methods `dorl evaluate` and `dorl train` know, by name, in two small registries.

An evaluation method turns an `EvalRequest` (scenario on the evaluation split, testbed values,
seeds, optional checkpoint, selector) into one episode result per seed; `evaluate` summarises
them as SPEC §2 metrics, mean and std over seeds. A training method builds a `Trainer`.
`register_eval_method` / `register_train_method` let another module (the MAPPO baseline) add
itself without touching the commands.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.numpy_policy import NumpyPolicy, PolicyFileError, PolicyRunner
from dorl_runtime.coordinator.selectors import make_selector, resolve_selector
from dorl_runtime.env.episodes import EpisodeResult, run_episode, summarise
from dorl_runtime.logs import get_logger

SHIPPED_CHECKPOINTS = "checkpoints"


class MethodError(ValueError):
    """A method cannot run as asked (unknown, missing selector, unusable checkpoint)."""


@dataclass(frozen=True)
class EvalRequest:
    cfg: ScenarioConfig  # split is forced to 'eval'
    values: np.ndarray
    seeds: tuple[int, ...]
    checkpoint: Path | None = None
    selector: str = "auto"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EvalMethod:
    name: str
    run: Callable[[EvalRequest], list[EpisodeResult]]
    description: str
    uses_checkpoint: bool = False


EVAL_METHODS: dict[str, EvalMethod] = {}
TRAIN_METHODS: dict[str, Callable[..., Any]] = {}


def register_eval_method(method: EvalMethod) -> None:
    EVAL_METHODS[method.name] = method


def register_train_method(name: str, build: Callable[..., Any]) -> None:
    """`build(scenario, learner, values, out_dir, selector, resume) -> Trainer`."""
    TRAIN_METHODS[name] = build


def shipped_checkpoint(method: str) -> Path:
    """The policy this package ships for `method` (trained by `dorl train`, see docs/learning.md)."""
    p = Path(str(resources.files("dorl_runtime.coordinator").joinpath(SHIPPED_CHECKPOINTS, f"{method}.npz")))
    if not p.is_file():
        raise MethodError(f"no shipped checkpoint for {method!r} ({p}); pass --checkpoint FILE")
    return p


def resolve_policy_path(path: Path | None, method: str) -> Path:
    """A policy .npz from --checkpoint: a file, a training run folder (its policy.npz) or, when
    absent, the shipped one."""
    if path is None:
        return shipped_checkpoint(method)
    if path.is_dir():
        path = path / "policy.npz"
    if path.suffix == ".pt":
        raise PolicyFileError(
            f"{path} is a resumable training checkpoint; evaluate the policy.npz next to it (or the run folder)"
        )
    return path


def _eval_cfg(req: EvalRequest) -> ScenarioConfig:
    return req.cfg.model_copy(update={"split": "eval"})


def _greedy(req: EvalRequest) -> list[EpisodeResult]:
    from dorl_runtime.env.world import World

    world = World(_eval_cfg(req), req.values)
    return [run_episode(world, "greedy", seed=s) for s in req.seeds]


def _epos(req: EvalRequest) -> list[EpisodeResult]:
    from dorl_runtime.env.world import World

    if resolve_selector(req.selector) != "epos":
        raise MethodError("the epos method needs the EPOS selector (dorl_runtime.epos.selector)")
    cfg = _eval_cfg(req)
    world = World(cfg, req.values, make_selector("epos", cfg), random_destinations=True)
    return [run_episode(world, "random-directions", seed=s) for s in req.seeds]


def _do_rl(req: EvalRequest) -> list[EpisodeResult]:
    from dorl_runtime.env.world import World

    path = resolve_policy_path(req.checkpoint, "do-rl")
    policy = NumpyPolicy.load(path)
    if policy.meta.get("method", "do-rl") != "do-rl":
        raise MethodError(f"{path} is a {policy.meta.get('method')!r} policy, not a do-rl one")
    cfg = _eval_cfg(req)
    world = World(cfg, req.values, make_selector(req.selector, cfg))
    policy.check_fits(world.obs_dim, world.U)
    trained = policy.meta.get("env", {}).get("selector")
    if trained and trained != resolve_selector(req.selector):
        get_logger("evaluate").warning("selector differs from training", trained=trained, now=resolve_selector(req.selector))
    return [run_episode(world, "policy", seed=s, policy=PolicyRunner(policy, world.U)) for s in req.seeds]


register_eval_method(EvalMethod("greedy", _greedy, "each drone alone to its best predicted cell (§6.2)"))
register_eval_method(EvalMethod("epos", _epos, "random directions and destinations, EPOS selection (§6.2)"))
register_eval_method(EvalMethod("do-rl", _do_rl, "PPO directions + EPOS plans (§5)", uses_checkpoint=True))


def _build_do_rl(*args: Any, **kwargs: Any):
    from dorl_runtime.coordinator.do_rl import build_do_rl_trainer

    return build_do_rl_trainer(*args, **kwargs)


register_train_method("do-rl", _build_do_rl)


def evaluate(name: str, req: EvalRequest) -> dict[str, Any]:
    """{'method', 'seeds', 'metrics': {metric: {'mean', 'std'}}} over the request's seeds."""
    if name not in EVAL_METHODS:
        raise MethodError(f"unknown method {name!r}; choose one of {', '.join(EVAL_METHODS)}")
    results = EVAL_METHODS[name].run(req)
    return {"method": name, "seeds": len(results), "metrics": summarise(results), "results": results}
