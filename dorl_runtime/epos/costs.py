"""EPOS cost functions, as I-EPOS defines them (package `func` and `PlanSelectionOptimizationFunction`).

Two forms of every global cost:
- the direct functions (`rmse(x, g)`, `var(x)`, ...) — the definitions, used for reporting;
- `GlobalCost`, which evaluates the same function from three moments of the candidate response
  x — Σx, Σx² and Σw·x for one goal-derived vector w. Moments add up, so an agent can score all of
  its plans on x = base + p from the moments of `base` plus per-plan constants and one dot product
  per plan: with sparse 0/1 plans that is a gather over the plan's few ones instead of a pass over
  every dimension. For integer-valued responses (drone plans, count targets) the moments are exact.

Statistics are population ones (divide by n), as in the reference's `Vector`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

GLOBAL_COSTS = ("rmse", "var", "epos-rmse", "rss", "xcorr", "sqr")
LOCAL_COSTS = ("disc", "index", "pref")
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
    return float(dsum / n), float(unfairness(dsum, dsq, n))


def objective(g, dsum, dsq, n, alpha, beta):
    """(1 − α − β)·G + α·unfairness + β·(Σ local / n); the global cost alone when α = β = 0.

    Written in the reference's operation order so exact ties stay exact ties.
    """
    combined = (1.0 - alpha - beta) * g + alpha * unfairness(dsum, dsq, n) + beta * (dsum / n)
    return np.where((np.asarray(alpha) > 0) | (np.asarray(beta) > 0), combined, g)


# --- moment form --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GlobalCost:
    """One global cost against one goal, evaluated from moments (Σx, Σx², Σw·x).

    `w` is the goal-derived weight vector (None for `var`). `moments` and `from_moments` work on
    any leading batch shape and reduce the last axis only, so a row's result never depends on what
    else is in the batch (the cores and the fast path must agree to the last bit).
    """

    name: str
    dim: int
    w: np.ndarray | None
    ww: float  # Σw² (or ‖g‖² for sqr/rmse)
    w_sum: float  # Σw
    goal_std: float

    @classmethod
    def build(cls, name: str, goal: np.ndarray | None, dim: int) -> GlobalCost:
        check_global_cost(name, goal, dim)
        if name == "var":
            return cls(name, dim, None, 0.0, 0.0, 0.0)
        g = np.asarray(goal, dtype=np.float64)
        if name in ("rmse", "sqr"):
            w = g.copy()
        elif name in ("epos-rmse", "xcorr"):
            w = g - g.mean()
        else:  # rss
            w = unit_length(g)
        w.setflags(write=False)
        return cls(name, dim, w, float(np.sum(w * w)), float(np.sum(w)), float(g.std()))

    def moments(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s1 = x.sum(axis=-1)
        s2 = (x * x).sum(axis=-1)
        sw = (x * self.w).sum(axis=-1) if self.w is not None else np.zeros_like(s1)
        return s1, s2, sw

    def from_moments(self, s1, s2, sw):
        d = float(self.dim)
        name = self.name
        if name in ("rmse", "sqr"):
            sq = np.maximum(s2 - 2.0 * sw + self.ww, 0.0)
            return sq if name == "sqr" else np.sqrt(sq / d)
        mean = s1 / d
        variance = np.maximum(s2 / d - mean * mean, 0.0)
        if name == "var":
            return variance
        if name == "rss":
            norm = np.sqrt(s2) + _EPS
            return np.maximum(s2 / (norm * norm) - 2.0 * sw / norm + self.ww, 0.0)
        std = np.sqrt(variance)
        dot_centred = sw - mean * self.w_sum  # Σ(g − ḡ)(x − x̄)
        if name == "xcorr":
            return -dot_centred / (d * self.goal_std * std + _EPS)
        a = std / (self.goal_std + _EPS)  # epos-rmse: ‖a·(g − ḡ) − (x − x̄)‖² expanded
        sq = a * a * self.ww - 2.0 * a * dot_centred + d * variance
        return np.sqrt(np.maximum(sq, 0.0) / d)

    def __call__(self, x: np.ndarray):
        return self.from_moments(*self.moments(np.asarray(x, dtype=np.float64)))
