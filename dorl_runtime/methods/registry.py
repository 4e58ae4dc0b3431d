"""Every method by name with its entry points, the one table `dorl evaluate`, `dorl train`,
`dorl demo` and `dorl experiment` run methods through (names and descriptions: `catalog.py`).

A method's `evaluate(EvalRequest) -> [EpisodeResult]` flies one episode per seed on the
evaluation split; a learning method also has `build_trainer(scenario, learner, values, out_dir,
selector, resume, tensorboard) -> Trainer` (torch, imported only when called).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dorl_runtime.env.episodes import EpisodeResult, summarise
from dorl_runtime.methods import do_rl, epos_baseline, greedy, mappo
from dorl_runtime.methods.catalog import METHOD_DESCRIPTIONS
from dorl_runtime.methods.evaluation import EvalRequest, MethodError


@dataclass(frozen=True)
class Method:
    name: str
    description: str
    evaluate: Callable[[EvalRequest], list[EpisodeResult]]
    build_trainer: Callable[..., Any] | None = None  # None: nothing to learn, no checkpoint

    @property
    def learns(self) -> bool:
        return self.build_trainer is not None


_ENTRY_POINTS: dict[str, tuple[Callable[[EvalRequest], list[EpisodeResult]], Callable[..., Any] | None]] = {
    "greedy": (greedy.evaluate, None),
    "epos": (epos_baseline.evaluate, None),
    "do-rl": (do_rl.evaluate, do_rl.build_trainer),
    "mappo": (mappo.evaluate, mappo.build_trainer),
}
METHODS: dict[str, Method] = {
    name: Method(name, description, *_ENTRY_POINTS[name]) for name, description in METHOD_DESCRIPTIONS.items()
}


def evaluate(name: str, req: EvalRequest) -> dict[str, Any]:
    """{'method', 'seeds', 'metrics': {metric: {'mean', 'std'}}} over the request's seeds."""
    if name not in METHODS:
        raise MethodError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    results = METHODS[name].evaluate(req)
    return {"method": name, "seeds": len(results), "metrics": summarise(results), "results": results}
