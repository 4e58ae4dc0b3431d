"""Every method by name, with its entry points: the one table `dorl evaluate`, `dorl train`,
`dorl demo` and `dorl experiment` read.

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


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("greedy", "each drone alone to its best predicted cell (§6.2)", greedy.evaluate),
        Method("epos", "random directions and destinations, EPOS selection (§6.2)", epos_baseline.evaluate),
        Method("do-rl", "PPO directions + EPOS plans (§5)", do_rl.evaluate, do_rl.build_trainer),
        Method("mappo", "PPO per minute on the timeslot world (§6.2)", mappo.evaluate, mappo.build_trainer),
    )
}
LEARNING_METHODS = tuple(name for name, m in METHODS.items() if m.learns)
# the order studies run the methods and list them: DO-RL, the one the others are compared to, first
COMPARED = ("do-rl", "epos", "mappo", "greedy")


def evaluate(name: str, req: EvalRequest) -> dict[str, Any]:
    """{'method', 'seeds', 'metrics': {metric: {'mean', 'std'}}} over the request's seeds."""
    if name not in METHODS:
        raise MethodError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    results = METHODS[name].evaluate(req)
    return {"method": name, "seeds": len(results), "metrics": summarise(results), "results": results}
