"""The §3.2 metrics of one period, as pure functions of the aggregated plan p and the values V.

p[n, s] counts the drones sensing cell n in minute s; v = p·V is the collected value (Eq. 2),
so a cell sensed by two drones counts twice — the paper's definition; `coverage` is the
de-duplicated alternative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dorl_runtime.config import RewardConfig


def efficiency(p: np.ndarray, V: np.ndarray) -> float:
    """Eq. 3: Σv / ΣV (0 when nothing is required)."""
    total = float(V.sum())
    return float((p * V).sum()) / total if total > 0 else 0.0


def sensing_mismatch(p: np.ndarray, V: np.ndarray) -> float:
    """RMSE between collected and required values, sqrt(Σ(v − V)² / (N·S)) = 1/Acc."""
    return float(np.sqrt(np.mean((p * V - V) ** 2.0)))


def accuracy(p: np.ndarray, V: np.ndarray) -> float:
    """Eq. 4: sqrt(N·S / Σ(v − V)²). A perfect match has no finite accuracy; it is reported
    as +inf rather than hidden behind an arbitrary cap."""
    rmse = sensing_mismatch(p, V)
    return 1.0 / rmse if rmse > 0 else float("inf")


def coverage(p: np.ndarray, V: np.ndarray) -> float:
    """Σ min(p, 1)·V / ΣV: what was seen at least once."""
    total = float(V.sum())
    return float((np.minimum(p, 1) * V).sum()) / total if total > 0 else 0.0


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
    drones is the team's Eq. 7 when S is additive (Eff is, exactly).

    `own[u]` are drone u's flat sensed indices n·S + s, one per entry of `energy`; needed for
    'difference'. `drones` is U (default: one per entry of `energy`): a drone process computes
    its own reward alone, from the swarm's aggregate and its own plan, nothing else.
    """
    energy = np.asarray(energy, dtype=np.float64)
    eff, acc = efficiency(p, V), accuracy(p, V)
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
        out[u] = team - (w.alpha1 * efficiency(q, V) + w.alpha2 * _finite(accuracy(q, V)))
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
    eff, acc = efficiency(p, V), accuracy(p, V)
    mean_e = float(energy.mean()) if energy.size else 0.0
    return PeriodMetrics(
        efficiency=eff,
        accuracy=acc,
        mismatch=sensing_mismatch(p, V),
        energy=mean_e,
        overall=overall(eff, acc, mean_e, w),
        coverage=coverage(p, V),
        battery_left=1.0 - mean_e,
    )


def energy_per_station(dest: np.ndarray, energy: np.ndarray, n_stations: int, battery_j: float) -> np.ndarray:
    """Joules each charging station delivers to recharge the drones that landed there."""
    return np.bincount(np.asarray(dest), weights=np.asarray(energy) * battery_j, minlength=n_stations)
