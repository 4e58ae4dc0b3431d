"""EPOS as the world model's plan selector (`dorl_runtime.env.selection.PlanSelector`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dorl_runtime.env.selection import CandidatePlans, SelectionResult
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult


def _weights(value) -> float | tuple[float, ...]:
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(float(x) for x in value)
    return float(value)


@dataclass(frozen=True, slots=True)
class EposSelector:
    """I-EPOS over the drones' candidate plans; drone u is agent u of the tree.

    `beta` may be one value or one per drone (SPEC: each drone may have its own β). The fast path
    is the default; `engine="cores"` runs the message-passing cores instead (same selections).
    """

    global_cost: str = "rmse"
    local_cost: str = "disc"
    alpha: float | tuple[float, ...] = 0.0
    beta: float | tuple[float, ...] = 0.0
    iterations: int = 40
    converge_after: int | None = None  # stop once the global cost is unchanged this many iterations
    children: int = 2
    engine: str = "fast"
    measure_bytes: bool = True

    def __post_init__(self) -> None:
        if self.engine not in ("fast", "cores"):
            raise ValueError(f"engine must be 'fast' or 'cores', got {self.engine!r}")
        self.config(0)  # validate the rest now, not at the first period

    def config(self, seed: int) -> EposConfig:
        return EposConfig(global_cost=self.global_cost, local_cost=self.local_cost, alpha=_weights(self.alpha),
                          beta=_weights(self.beta), iterations=self.iterations, children=self.children, seed=seed,
                          converge_after=self.converge_after)

    @classmethod
    def from_config(cls, section, **kw) -> EposSelector:
        """The selector a scenario's `epos` section describes (`dorl_runtime.config.EposSection`)."""
        return cls(iterations=section.iterations, converge_after=section.converge_after or None, **kw)

    def run(self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int) -> EposResult:
        """The full EPOS result (every iteration's costs and selections)."""
        if not candidates:
            raise ValueError("no candidates to select from")
        plans = tuple(PlanSet.from_padded(c.padded, c.costs, c.dim) for c in candidates)
        problem = EposProblem(plans=plans, goal=np.asarray(goal, dtype=np.float64))
        cfg = self.config(seed)
        if self.engine == "cores":
            return run_cores(problem, cfg)
        return run_fast(problem, cfg, measure_bytes=self.measure_bytes)

    def select(self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int) -> SelectionResult:
        res = self.run(candidates, goal, seed=seed)
        info = {
            "global_cost": res.global_cost[-1],
            "initial_global_cost": res.global_cost[0],
            "local_cost": res.local_cost[-1],
            "unfairness": res.unfairness[-1],
            "iterations": float(res.iterations),
            "messages": float(res.messages),
            "bytes": float(res.bytes),
            "wall_s": res.wall_s,
        }
        return SelectionResult(indices=res.final, info=info)
