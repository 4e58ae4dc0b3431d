"""The §3.2 metrics of one period, as pure functions of the aggregated plan p and the values V.

p[n, s] counts the drones sensing cell n in minute s. What they collect there (Eq. 2) depends on
`over_sensing`: 'once' (the default) v = min(p, 1)·V, a cell-minute's vehicles are detected once
however many drones see them, because simultaneous drones "collect the same data" (the paper's
appendix, mobility range), so Eff ≤ 1; 'count' v = p·V, k drones collect k times, the literal
reading, under which piling drones onto the busiest cell inflates Eff without bound. `coverage`
is always the 'once' value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from dorl_runtime.config import RewardConfig

OverSensing = Literal["once", "count"]


def collected(p: np.ndarray, V: np.ndarray, over_sensing: OverSensing = "once") -> np.ndarray:
    """Eq. 2: v, what the drones collected at each cell-minute."""
    if over_sensing == "once":
        return np.minimum(p, 1) * V
    if over_sensing == "count":
        return p * V
    raise ValueError(f"over_sensing must be 'once' or 'count', got {over_sensing!r}")


def efficiency(p: np.ndarray, V: np.ndarray, over_sensing: OverSensing = "once") -> float:
    """Eq. 3: Σv / ΣV (0 when nothing is required)."""
    total = float(V.sum())
    return float(collected(p, V, over_sensing).sum()) / total if total > 0 else 0.0


def sensing_mismatch(p: np.ndarray, V: np.ndarray, over_sensing: OverSensing = "once") -> float:
    """RMSE between collected and required values, sqrt(Σ(v − V)² / (N·S)) = 1/Acc."""
    return float(np.sqrt(np.mean((collected(p, V, over_sensing) - V) ** 2.0)))


def accuracy(p: np.ndarray, V: np.ndarray, over_sensing: OverSensing = "once") -> float:
    """Eq. 4: sqrt(N·S / Σ(v − V)²). A perfect match has no finite accuracy; it is reported
    as +inf rather than hidden behind an arbitrary cap."""
    rmse = sensing_mismatch(p, V, over_sensing)
    return 1.0 / rmse if rmse > 0 else float("inf")


def coverage(p: np.ndarray, V: np.ndarray) -> float:
    """Σ min(p, 1)·V / ΣV: what was seen at least once (Eff under 'once')."""
    return efficiency(p, V, "once")


def overall(eff: float, acc: float, mean_energy: float, w: RewardConfig) -> float:
    """Eq. 7 for one period: α1·Eff + α2·Acc − α3·mean_u E."""
    return w.alpha1 * eff + w.alpha2 * acc - w.alpha3 * mean_energy


def drone_rewards(
    p: np.ndarray, V: np.ndarray, energy: np.ndarray, w: RewardConfig,
    own: Sequence[np.ndarray] | None = None, drones: int | None = None,
) -> np.ndarray:
    """Each drone's reward for one period, by `w.credit`:

    'shared' (§5.1, the paper's literal reward): r_u = α1·Eff + α2·Acc − α3·E_u, the team's Eff
    and Acc, each drone's own energy;
    'difference': r_u = U·[S(p) − S(p − p_u)] − α3·E_u with S = α1·Eff + α2·Acc, what the team's
    sensing gains from drone u's plan p_u (the difference reward), scaled so that the mean over
    drones is the team's Eq. 7 when S is additive (Eff is exactly, under 'count'; under 'once' a
    cell-minute two drones share is credited to neither, since either alone would have seen it).

    `own[u]` are drone u's flat sensed indices n·S + s, one per entry of `energy`; needed for
    'difference'. `drones` is U (default: one per entry of `energy`): a drone process computes
    its own reward alone, from the swarm's aggregate and its own plan, nothing else.
    """
    energy = np.asarray(energy, dtype=np.float64)
    how = w.over_sensing
    eff, acc = efficiency(p, V, how), accuracy(p, V, how)
    if w.credit == "shared":
        return w.alpha1 * eff + w.alpha2 * acc - w.alpha3 * energy
    if own is None or len(own) != energy.size:
        raise ValueError(f"difference rewards need each drone's own plan ({energy.size}), got "
                         f"{'none' if own is None else len(own)}")
    team = w.alpha1 * eff + w.alpha2 * _finite(acc)
    flat = p.reshape(-1)
    out = np.empty(energy.size)
    for u, idx in enumerate(own):
        without = flat.copy()
        np.subtract.at(without, np.asarray(idx, dtype=np.int64), 1)
        q = without.reshape(p.shape)
        out[u] = team - (w.alpha1 * efficiency(q, V, how) + w.alpha2 * _finite(accuracy(q, V, how)))
    return (energy.size if drones is None else drones) * out - w.alpha3 * energy


def _finite(acc: float) -> float:
    return acc if np.isfinite(acc) else 0.0


@dataclass(frozen=True, slots=True)
class PeriodMetrics:
    efficiency: float
    accuracy: float
    mismatch: float
    energy: float  # mean over drones, fraction of a battery
    overall: float
    coverage: float
    battery_left: float  # mean over drones after the period, fraction of a battery

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


METRIC_NAMES = tuple(PeriodMetrics.__dataclass_fields__)


def period_metrics(p: np.ndarray, V: np.ndarray, energy: np.ndarray, w: RewardConfig) -> PeriodMetrics:
    energy = np.asarray(energy, dtype=np.float64)
    how = w.over_sensing
    eff, acc = efficiency(p, V, how), accuracy(p, V, how)
    mean_e = float(energy.mean()) if energy.size else 0.0
    return PeriodMetrics(
        efficiency=eff,
        accuracy=acc,
        mismatch=sensing_mismatch(p, V, how),
        energy=mean_e,
        overall=overall(eff, acc, mean_e, w),
        coverage=coverage(p, V),
        battery_left=1.0 - mean_e,
    )


def energy_per_station(dest: np.ndarray, energy: np.ndarray, n_stations: int, battery_j: float) -> np.ndarray:
    """Joules each charging station delivers to recharge the drones that landed there."""
    return np.bincount(np.asarray(dest), weights=np.asarray(energy) * battery_j, minlength=n_stations)
