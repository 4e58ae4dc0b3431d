"""The seam between the world model and plan selection.

Each period, every drone offers the plans of the direction group it chose; a `PlanSelector`
picks one plan per drone. The real selector is EPOS (`dorl_runtime.epos.selector`); the simple
selectors here serve tests and baselines and define what a selector must do.

Plans are 0/1 vectors over the flattened N×S grid (index n·S + s) with few ones, so they are
passed sparsely: the flat indices of their ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True, slots=True)
class CandidatePlans:
    """One agent's candidate plans: `ones[l]` are the flat indices where plan l is 1."""

    ones: tuple[np.ndarray, ...]
    costs: np.ndarray
    dim: int

    def __post_init__(self) -> None:
        if len(self.ones) == 0:
            raise ValueError("an agent must offer at least one plan")
        if len(self.ones) != len(self.costs):
            raise ValueError(f"{len(self.ones)} plans but {len(self.costs)} costs")

    def __len__(self) -> int:
        return len(self.ones)

    def dense(self) -> np.ndarray:
        """(L, dim) float64 matrix; for small instances and references only."""
        out = np.zeros((len(self.ones), self.dim))
        for l, idx in enumerate(self.ones):
            np.add.at(out[l], idx, 1.0)
        return out


@dataclass(frozen=True, slots=True)
class SelectionResult:
    """The chosen plan index per agent, plus what the selector measured (costs, messages)."""

    indices: tuple[int, ...]
    info: Mapping[str, float] = field(default_factory=dict)


@runtime_checkable
class PlanSelector(Protocol):
    def select(
        self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int
    ) -> SelectionResult:
        """Choose one plan per agent so that the plans' sum matches `goal` (length dim)."""
        ...


def aggregate(candidates: Sequence[CandidatePlans], indices: Sequence[int]) -> np.ndarray:
    """Sum of the chosen plans as a dense vector of counts."""
    dim = candidates[0].dim
    total = np.zeros(dim, dtype=np.int64)
    for cand, i in zip(candidates, indices):
        np.add.at(total, cand.ones[i], 1)
    return total


class RandomSelector:
    """Each agent takes a uniformly random plan: no coordination at all."""

    def select(
        self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int
    ) -> SelectionResult:
        rng = np.random.default_rng(seed)
        return SelectionResult(tuple(int(rng.integers(len(c))) for c in candidates))


class SequentialGreedySelector:
    """Agents in order each pick the plan that best lowers the RMSE of the running sum to the goal.

    One pass, no iterations and no revisions: a cheap, deterministic coordinated selector for
    tests (ties go to the lowest cost, then the lowest index).
    """

    def select(
        self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int
    ) -> SelectionResult:
        goal = np.asarray(goal, dtype=np.float64)
        running = np.zeros_like(goal)
        chosen: list[int] = []
        for cand in candidates:
            # ||r + p - g||² - ||r - g||² = Σ_{i∈p} (2(r_i - g_i) + 1) for 0/1 plans
            resid = 2.0 * (running - goal) + 1.0
            deltas = np.array([resid[idx].sum() for idx in cand.ones])
            order = np.lexsort((np.arange(len(cand)), cand.costs, deltas))
            best = int(order[0])
            chosen.append(best)
            np.add.at(running, cand.ones[best], 1.0)
        return SelectionResult(tuple(chosen))
