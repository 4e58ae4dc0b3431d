"""EPOS cost functions, as I-EPOS defines them (package `func` and `PlanSelectionOptimizationFunction`).

The plain functions (`rmse(x, g)`, `var(x)`, ...) are the definitions; `GlobalCost` is what agents
decide with: the same functions in the reference's arithmetic, and a moment form for sparse plans.
Statistics are population ones (divide by n), as in the reference's `Vector`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dorl_runtime.epos.cost_names import GLOBAL_COSTS, LOCAL_COSTS

_EPS = 1e-10  # the reference's guard against a zero standard deviation or norm


# --- direct definitions -------------------------------------------------------------------------


def rmse(x: np.ndarray, goal: np.ndarray) -> float:
    """sqrt(mean((x − g)²)): the paper's Eq. 12."""
    d = np.asarray(x, dtype=np.float64) - goal
    return float(np.sqrt(np.mean(d * d)))


def var(x: np.ndarray, goal: np.ndarray | None = None) -> float:
    """Population variance of x; the goal is ignored (reference `VarCostFunction`)."""
    x = np.asarray(x, dtype=np.float64)
    c = x - x.mean()
    return float(np.mean(c * c))


def epos_rmse(x: np.ndarray, goal: np.ndarray) -> float:
    """RMSE between x and the goal rescaled to x's mean and std (reference `RMSECostFunction`)."""
    x = np.asarray(x, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    scaled = (g - g.mean()) * (x.std() / (g.std() + _EPS)) + x.mean()
    return rmse(scaled, x)


def sqr(x: np.ndarray, goal: np.ndarray) -> float:
    """Σ(x − g)² (reference `SqrDistCostFunction`)."""
    d = np.asarray(x, dtype=np.float64) - goal
    return float(np.sum(d * d))


def xcorr(x: np.ndarray, goal: np.ndarray) -> float:
    """−Pearson correlation of x and g, zero lag (reference `CrossCorrelationCostFunction`)."""
    x = np.asarray(x, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    num = np.sum((x - x.mean()) * (g - g.mean()))
    return float(-num / (x.size * g.std() * x.std() + _EPS))


def unit_length(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / (np.sqrt(np.sum(v * v)) + _EPS)


def rss(x: np.ndarray, goal: np.ndarray) -> float:
    """Σ(x̃ − g̃)² with both signals scaled to unit length (reference `RSSCostFunction`)."""
    d = unit_length(x) - unit_length(goal)
    return float(np.sum(d * d))


DIRECT: dict[str, Callable[[np.ndarray, np.ndarray], float]] = {
    "rmse": rmse, "var": var, "epos-rmse": epos_rmse, "rss": rss, "xcorr": xcorr, "sqr": sqr,
}


def global_cost(name: str, x: np.ndarray, goal: np.ndarray | None) -> float:
    check_global_cost(name, goal, np.asarray(x).shape[-1])
    return DIRECT[name](x, goal)


def needs_goal(name: str) -> bool:
    return name != "var"


def check_global_cost(name: str, goal: np.ndarray | None, dim: int) -> None:
    if name not in DIRECT:
        raise ValueError(f"unknown global cost {name!r}; choose one of {', '.join(GLOBAL_COSTS)}")
    if needs_goal(name):
        if goal is None:
            raise ValueError(f"global cost {name!r} needs a goal (target) vector")
        if np.shape(goal) != (dim,):
            raise ValueError(f"goal has shape {np.shape(goal)}, plans have {dim} dimensions")


# --- local costs, unfairness and the agent objective ------------------------------------------


def local_costs(name: str, plan_costs: np.ndarray) -> np.ndarray:
    """Local cost of each plan: `disc` its cost, `index` its position, `pref` 1 − cost.

    A NaN cost counts as 0 for `disc` and `pref`, as in the reference.
    """
    c = np.asarray(plan_costs, dtype=np.float64)
    if name == "disc":
        return np.where(np.isnan(c), 0.0, c)
    if name == "pref":
        return np.where(np.isnan(c), 0.0, 1.0 - c)
    if name == "index":
        return np.arange(c.size, dtype=np.float64)
    raise ValueError(f"unknown local cost {name!r}; choose one of {', '.join(LOCAL_COSTS)}")


def unfairness(dsum, dsq, n):
    """Population std of the local costs from their sum and sum of squares over n agents.

    Differences below 1e-9 are rounding and count as 0 (reference); a negative remainder, which
    only rounding can produce, is clamped to 0 where the reference would fail on a NaN.
    """
    diff = np.asarray(dsq / n - (dsum / n) * (dsum / n), dtype=np.float64)
    diff = np.where(np.abs(diff) < 1e-9, 0.0, diff)
    out = np.sqrt(np.maximum(diff, 0.0))
    return float(out) if out.ndim == 0 else out


def local_cost_sum(dsum: float, dsq: float, n: int) -> tuple[float, float]:
    """(mean local cost, unfairness) of n agents from Σ local cost and Σ local cost²."""
    dsum, dsq = float(dsum), float(dsq)
    diff = dsq / n - (dsum / n) * (dsum / n)  # the same arithmetic as `unfairness`, on scalars
    return dsum / n, math.sqrt(diff) if diff >= 1e-9 else 0.0


def objective(g, dsum, dsq, n, alpha, beta, *, any_alpha: bool = True):
    """(1 − α − β)·G + α·unfairness + β·(Σ local / n); the global cost alone when α = β = 0.

    Written in the reference's operation order so exact ties stay exact ties. `any_alpha=False`
    (every α is 0) skips the unfairness term: 0·u = +0.0 and x + 0.0 = x, so the bits are the same.
    """
    combined = (1.0 - alpha - beta) * g
    if any_alpha:
        combined = combined + alpha * unfairness(dsum, dsq, n)
    combined = combined + beta * (dsum / n)
    return np.where((np.asarray(alpha) > 0) | (np.asarray(beta) > 0), combined, g)


# --- the forms agents decide with ----------------------------------------------------------------


def seq_sum(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """Left-to-right sum over one axis, as a Java for-loop adds (numpy's sum over the innermost
    axis is pairwise). Over axis 0 of a C-contiguous array numpy's reduction already adds row
    after row — the fast way, when the caller lays the summed axis out first."""
    if axis == 0 and a.flags.c_contiguous:
        return np.add.reduce(a, axis=0)
    return np.moveaxis(a.cumsum(axis=axis), axis, -1)[..., -1]


def _java_var(x: np.ndarray, axis: int = -1) -> np.ndarray:
    n = x.shape[axis]
    mean = seq_sum(x, axis) / n
    c = x - (mean[None] if axis == 0 else mean[..., None])
    return seq_sum(c * c, axis) / n


@dataclass(frozen=True, slots=True)
class GlobalCost:
    """One global cost against one goal, in two exact-to-the-bit evaluation forms.

    `direct(x)` computes the cost of dense responses in the reference's operation order
    (left-to-right sums, the same subtractions and scalings), so where I-EPOS sees an exact tie
    so do we, and the tie-break draws stay in step. `from_moments(Σx, Σx², Σg·x)` serves integer
    problems — sparse integer plans and an integer goal, the drone case: moments add up, so all
    plans are scored from the base's moments, per-plan constants and one gather per plan, and
    because every moment is an exact integer, any way of summing them gives the same bits.

    `integral` says which form the agents use for the whole problem. Both forms work on any
    leading batch shape and reduce the last axis only, so a row's result never depends on the
    rest of the batch (the cores and the fast path agree to the last bit).
    """

    name: str
    dim: int
    goal: np.ndarray | None
    integral: bool  # decide from moments (exact integers) rather than in the reference's order
    gg: float  # Σg²
    g_sum: float  # Σg
    g_norm: float  # ‖g‖
    gc2: float  # Σ(g − ḡ)²
    goal_std: float
    goal_centred: np.ndarray | None  # g − mean(g), as the reference subtracts it
    goal_unit: np.ndarray | None  # g / (‖g‖ + 1e-10)

    @classmethod
    def build(cls, name: str, goal: np.ndarray | None, dim: int, *, integral: bool = False) -> GlobalCost:
        check_global_cost(name, goal, dim)
        if name == "var" or goal is None:
            return cls(name, dim, None, integral, 0.0, 0.0, 0.0, 0.0, 0.0, None, None)
        g = np.array(goal, dtype=np.float64)
        if integral and not np.all(g == np.round(g)):
            raise ValueError("an integral cost model needs an integer-valued goal")
        mean = seq_sum(g) / dim
        centred = g - mean
        norm = float(np.sqrt(seq_sum(g * g)))
        unit = g / (norm + _EPS)
        for a in (g, centred, unit):
            a.setflags(write=False)
        return cls(name, dim, g, integral, float(np.sum(g * g)), float(np.sum(g)), norm,
                   float(np.sum(centred * centred)), float(np.sqrt(_java_var(g))), centred, unit)

    # --- direct, reference order ----------------------------------------------------------------

    def direct(self, x: np.ndarray, axis: int = -1):
        """Costs of responses laid along `axis` (-1, or 0 for a contiguous dims-first array)."""
        x = np.asarray(x, dtype=np.float64)
        n = float(self.dim)
        name = self.name
        if axis == 0:  # vectors along axis 0 broadcast as columns, per-response scalars as rows
            vec = lambda v: v.reshape((-1,) + (1,) * (x.ndim - 1))  # noqa: E731
            per = lambda s: s[None]  # noqa: E731
        else:
            vec = lambda v: v  # noqa: E731
            per = lambda s: s[..., None]  # noqa: E731
        if name == "var":
            return _java_var(x, axis)
        if name in ("rmse", "sqr"):
            d = x - vec(self.goal)
            sq = seq_sum(d * d, axis)
            return sq if name == "sqr" else np.sqrt(sq / n)
        if name == "rss":
            norm = np.sqrt(seq_sum(x * x, axis))
            d = x / per(norm + _EPS) - vec(self.goal_unit)
            return seq_sum(d * d, axis)
        mean = seq_sum(x, axis) / n
        std = np.sqrt(_java_var(x, axis))
        if name == "xcorr":
            total = seq_sum((x - per(mean)) * vec(self.goal_centred), axis)
            return -1.0 * (total / (n * self.goal_std * std + _EPS))
        scaled = vec(self.goal_centred) * per(std / (self.goal_std + _EPS)) + per(mean)
        d = scaled - x  # epos-rmse
        return np.sqrt(seq_sum(d * d, axis) / n)

    def __call__(self, x: np.ndarray):
        """The cost of dense responses in the form the agents decide with."""
        return self.from_moments(*self.moments(x)) if self.integral else self.direct(x)

    # --- moments ----------------------------------------------------------------------------------

    def moments(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Σx, Σx², Σg·x) over the last axis."""
        x = np.asarray(x, dtype=np.float64)
        s1 = x.sum(axis=-1)
        s2 = (x * x).sum(axis=-1)
        sg = (x * self.goal).sum(axis=-1) if self.goal is not None else np.zeros_like(s1)
        return s1, s2, sg

    def from_moments(self, s1, s2, sg):
        d = float(self.dim)
        name = self.name
        if name in ("rmse", "sqr"):
            sq = np.maximum(s2 - 2.0 * sg + self.gg, 0.0)
            return sq if name == "sqr" else np.sqrt(sq / d)
        mean = s1 / d
        variance = np.maximum(s2 / d - mean * mean, 0.0)
        if name == "var":
            return variance
        if name == "rss":  # ‖x/(‖x‖+ε) − g/(‖g‖+ε)‖² expanded
            nx = np.sqrt(s2) + _EPS
            ng = self.g_norm + _EPS
            return np.maximum(s2 / (nx * nx) - 2.0 * sg / (nx * ng) + self.gg / (ng * ng), 0.0)
        std = np.sqrt(variance)
        dot_centred = sg - self.g_sum * s1 / d  # Σ(g − ḡ)(x − x̄)
        if name == "xcorr":
            return -dot_centred / (d * self.goal_std * std + _EPS)
        a = std / (self.goal_std + _EPS)  # epos-rmse: ‖a·(g − ḡ) − (x − x̄)‖² expanded
        sq = a * a * self.gc2 - 2.0 * a * dot_centred + d * variance
        return np.sqrt(np.maximum(sq, 0.0) / d)
