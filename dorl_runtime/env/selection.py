"""The seam between the world model and plan selection.

Each period, every drone offers the plans of the direction group it chose; a `PlanSelector`
picks one plan per drone. The real selector is EPOS (`dorl_runtime.epos.selector`), which plugs
in from the epos side (nothing in env imports epos); the simple selectors here serve tests and
baselines and define what a selector must do, and `TimedSelector` wraps any selector to add up
the time spent selecting.

Plans are 0/1 vectors over the flattened N×S grid (index n·S + s) with few ones, so they are
passed sparsely: the flat indices of their ones.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


def pad_ragged(flat: np.ndarray, lengths: np.ndarray, fill: int) -> np.ndarray:
    """Rows flat[…] of the given lengths as one (n, max length) int64 matrix, each row sorted and
    padded at its end with `fill` (≥ every index), in one vectorised pass."""
    lengths = np.asarray(lengths, dtype=np.int64)
    out = np.full((len(lengths), max(1, int(lengths.max(initial=0)))), fill, dtype=np.int64)
    first = np.cumsum(lengths) - lengths
    rows = np.repeat(np.arange(len(lengths)), lengths)
    out[rows, np.arange(int(lengths.sum())) - np.repeat(first, lengths)] = flat
    out.sort(axis=1)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class CandidatePlans:
    """One agent's candidate plans as an (L, K) matrix of flat indices: row l holds the indices
    where plan l is 1, sorted, padded at the end with `dim` (an index twice counts 2).

    The padded matrix is what selectors compute with (one gather scores every plan), and what a
    period's `PlanBook` slices without copying; `from_ones` builds it from a list of index arrays.
    """

    padded: np.ndarray
    costs: np.ndarray
    dim: int

    def __post_init__(self) -> None:
        if self.padded.ndim != 2 or self.padded.shape[0] == 0:
            raise ValueError("an agent must offer at least one plan")
        if self.padded.shape[0] != len(self.costs):
            raise ValueError(f"{self.padded.shape[0]} plans but {len(self.costs)} costs")

    @classmethod
    def from_ones(cls, ones: Sequence[np.ndarray], costs, dim: int) -> CandidatePlans:
        if len(ones) == 0:
            raise ValueError("an agent must offer at least one plan")
        rows = [np.asarray(o, dtype=np.int64).ravel() for o in ones]
        for l, r in enumerate(rows):
            if r.size and (r.min() < 0 or r.max() >= dim):
                raise ValueError(f"plan {l} has an index outside [0, {dim})")
        padded = pad_ragged(np.concatenate(rows), np.array([r.size for r in rows]), dim)
        return cls(padded=padded, costs=np.asarray(costs, dtype=np.float64), dim=dim)

    def __len__(self) -> int:
        return int(self.padded.shape[0])

    @property
    def ones(self) -> tuple[np.ndarray, ...]:
        """Each plan's flat indices (for references and small instances)."""
        return tuple(row[row < self.dim] for row in self.padded)

    def plan(self, l: int) -> np.ndarray:
        row = self.padded[l]
        return row[row < self.dim]

    def dense(self) -> np.ndarray:
        """(L, dim) float64 matrix; for small instances and references only."""
        out = np.zeros((len(self), self.dim + 1))
        np.add.at(out, (np.arange(len(self))[:, None], self.padded), 1.0)
        return out[:, : self.dim]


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
        np.add.at(total, cand.plan(i), 1)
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
        running = np.zeros(goal.size + 1)  # the last slot is the padding's, and stays 0
        resid = np.zeros(goal.size + 1)
        chosen: list[int] = []
        for cand in candidates:
            # ||r + p - g||² - ||r - g||² = Σ_{i∈p} (2(r_i - g_i) + 1) for 0/1 plans
            resid[:-1] = 2.0 * (running[:-1] - goal) + 1.0
            deltas = resid[cand.padded].sum(axis=1)
            order = np.lexsort((np.arange(len(cand)), cand.costs, deltas))
            best = int(order[0])
            chosen.append(best)
            np.add.at(running, cand.plan(best), 1.0)
        return SelectionResult(tuple(chosen))


class TimedSelector:
    """Wraps a selector and adds up the seconds spent selecting (for the time breakdown)."""

    def __init__(self, inner: PlanSelector) -> None:
        self.inner = inner
        self.seconds = 0.0
        self.calls = 0

    def select(self, candidates: Sequence[CandidatePlans], goal: np.ndarray, *, seed: int) -> SelectionResult:
        t = time.perf_counter()
        try:
            return self.inner.select(candidates, goal, seed=seed)
        finally:
            self.seconds += time.perf_counter() - t
            self.calls += 1
