"""An EPOS run's inputs (config, problem) and outputs (result), shared by every engine."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dorl_runtime.epos.costs import GLOBAL_COSTS, LOCAL_COSTS, GlobalCost, local_cost_sum
from dorl_runtime.epos.plans import PlanSet


def _per_agent(name: str, value, agents: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(agents, float(arr))
    if arr.shape != (agents,):
        raise ValueError(f"{name} needs one value or one per agent ({agents}), got {arr.size}")
    return arr


@dataclass(frozen=True, slots=True)
class EposConfig:
    """How agents select plans; α and β may be one value or one per agent (in problem order)."""

    global_cost: str = "rmse"
    local_cost: str = "disc"
    alpha: float | tuple[float, ...] = 0.0
    beta: float | tuple[float, ...] = 0.0
    iterations: int = 40
    children: int = 2
    seed: int = 0
    timeout: float | None = None  # seconds a core waits before resending and reporting Stalled
    converge_after: int | None = None  # stop once the global cost is unchanged this many iterations
    # how agents compute costs: "reference" (I-EPOS's operation order, bit-exact with it),
    # "integer" (exact moments, fast for sparse integer plans) or "auto" (integer for sparse
    # integer plans with an integer goal, reference otherwise). Every agent of a run must agree.
    arithmetic: str = "auto"

    def __post_init__(self) -> None:
        if self.arithmetic not in ("auto", "reference", "integer"):
            raise ValueError(f"arithmetic {self.arithmetic!r}: choose auto, reference or integer")
        if self.global_cost not in GLOBAL_COSTS:
            raise ValueError(f"global_cost {self.global_cost!r}: choose one of {', '.join(GLOBAL_COSTS)}")
        if self.local_cost not in LOCAL_COSTS:
            raise ValueError(f"local_cost {self.local_cost!r}: choose one of {', '.join(LOCAL_COSTS)}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not 1 <= self.children <= 16:
            raise ValueError(f"children must be in [1, 16] (2^children combinations), got {self.children}")
        if self.timeout is not None and self.timeout <= 0:
            raise ValueError(f"timeout must be > 0 seconds, got {self.timeout}")
        if self.converge_after is not None and self.converge_after < 1:
            raise ValueError(f"converge_after must be >= 1, got {self.converge_after}")
        for name in ("alpha", "beta"):
            arr = np.atleast_1d(np.asarray(getattr(self, name), dtype=np.float64))
            if arr.size == 0 or not np.all((arr >= 0) & (arr <= 1)):
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")

    def weights(self, agents: int) -> tuple[np.ndarray, np.ndarray]:
        alpha = _per_agent("alpha", self.alpha, agents)
        beta = _per_agent("beta", self.beta, agents)
        if np.any(alpha + beta > 1 + 1e-12):
            raise ValueError("alpha + beta must be <= 1 for every agent")
        return alpha, beta


@dataclass(frozen=True, slots=True)
class EposProblem:
    """The agents' plans (in problem order), their ids and the goal."""

    plans: tuple[PlanSet, ...]
    goal: np.ndarray | None
    ids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.plans:
            raise ValueError("an EPOS problem needs at least one agent")
        dims = {p.dim for p in self.plans}
        if len(dims) != 1:
            raise ValueError(f"all plans must have one length, got {sorted(dims)}")
        if not self.ids:
            object.__setattr__(self, "ids", tuple(range(len(self.plans))))
        if len(self.ids) != len(self.plans) or len(set(self.ids)) != len(self.ids):
            raise ValueError("ids must be unique, one per agent")
        if self.goal is not None:
            goal = np.asarray(self.goal, dtype=np.float64)
            if goal.shape != (self.dim,):
                raise ValueError(f"goal has {goal.size} values, plans have {self.dim}")
            goal.setflags(write=False)
            object.__setattr__(self, "goal", goal)

    @property
    def dim(self) -> int:
        return self.plans[0].dim

    @property
    def agents(self) -> int:
        return len(self.plans)

    @property
    def integral(self) -> bool:
        """Sparse integer plans and an integer goal (drones): agents decide from exact moments."""
        goal_ok = self.goal is None or bool(np.all(self.goal == np.round(self.goal)))
        return goal_ok and all(p.sparse for p in self.plans)

    def model(self, config: EposConfig) -> GlobalCost:
        return decision_model(config, self.goal, self.dim, all_sparse=all(p.sparse for p in self.plans))


def decision_model(config: EposConfig, goal: np.ndarray | None, dim: int, *, all_sparse: bool) -> GlobalCost:
    """The cost model every agent of a run must decide with (what `EposProblem.model` builds).

    A driver whose agents each hold only their own plans passes `all_sparse` as agreed for the
    run (or sets `config.arithmetic` explicitly); agents that build different models can break
    ties differently.
    """
    goal_integral = goal is None or bool(np.all(np.asarray(goal) == np.round(goal)))
    if config.arithmetic == "auto":
        integral = all_sparse and goal_integral
    else:
        integral = config.arithmetic == "integer"
    return GlobalCost.build(config.global_cost, goal, dim, integral=integral)


@dataclass(slots=True)
class EposResult:
    """Per-iteration measurements, as the reference's loggers record them at the root."""

    global_cost: list[float] = field(default_factory=list)
    local_cost: list[float] = field(default_factory=list)  # mean local cost of the selections
    unfairness: list[float] = field(default_factory=list)  # std of the agents' local costs
    selected: list[tuple[int, ...]] = field(default_factory=list)  # plan index per agent (problem order)
    global_response: np.ndarray | None = None  # after the last iteration
    messages: int = 0
    bytes: int = 0
    wall_s: float = 0.0
    engine: str = ""

    @property
    def iterations(self) -> int:
        return len(self.global_cost)

    @property
    def final(self) -> tuple[int, ...]:
        return self.selected[-1]

    def record(self, model: GlobalCost, response: np.ndarray, dsum: float, dsq: float, n: int,
               selected: Sequence[int]) -> None:
        self.global_cost.append(float(model.direct(response)))
        local, unfair = local_cost_sum(dsum, dsq, n)
        self.local_cost.append(local)
        self.unfairness.append(unfair)
        self.selected.append(tuple(int(s) for s in selected))
        self.global_response = np.asarray(response, dtype=np.float64).copy()

    def record_all(self, model: GlobalCost, responses: Sequence[np.ndarray], dsums: Sequence[float],
                   dsqs: Sequence[float], n: int, selected: Sequence[Sequence[int]]) -> None:
        """`record` for many iterations at once (the cost of each row is the same bits)."""
        if not responses:
            return
        costs = model.direct(np.stack(responses))
        for cost, dsum, dsq, sel in zip(costs.tolist(), dsums, dsqs, selected):
            local, unfair = local_cost_sum(dsum, dsq, n)
            self.global_cost.append(cost)
            self.local_cost.append(local)
            self.unfairness.append(unfair)
            self.selected.append(tuple(sel))
        self.global_response = np.asarray(responses[-1], dtype=np.float64).copy()

    def to_json(self) -> dict:
        return {
            "global_cost": self.global_cost,
            "local_cost": self.local_cost,
            "unfairness": self.unfairness,
            "selected": [list(s) for s in self.selected],
            "messages": self.messages,
            "bytes": self.bytes,
            "wall_s": self.wall_s,
        }
