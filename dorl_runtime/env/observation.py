"""A drone's observation (SPEC §4), as one pure function of what the drone itself knows.

The in-process `World` calls it for all drones at once and a drone process for its own row; the
rows are the same numbers either way (every operation is elementwise or per row), which is
what lets a swarm of drone processes fly exactly the episodes of `dorl evaluate`.
"""

from __future__ import annotations

import numpy as np

PERIODS_PER_DAY = 48  # 30-minute periods


def observation_dim(stations: int, cells: int) -> int:
    return stations + 1 + 3 * cells + 2


def observations(
    stations: np.ndarray,
    battery_left: np.ndarray,
    last_own: np.ndarray,
    last_aggregate: np.ndarray,
    v_hat: np.ndarray,
    period: int,
    n_stations: int,
    slots: int,
) -> np.ndarray:
    """(U, stations + 1 + 3·N + 2) float32 rows: station one-hot, battery left, own last plan and
    the others' aggregate (per-cell minutes / S), predicted requirement per cell (/ its max), time
    of day (sin, cos of the period's phase in the day).

    stations (U,), battery_left (U,), last_own (U, N) per-cell minutes of each drone's last plan,
    last_aggregate (N,) per-cell minutes of all drones' last plans, v_hat (N, S) the prediction.
    """
    stations = np.asarray(stations, dtype=np.int64)
    U, N = len(stations), last_own.shape[1]
    onehot = np.zeros((U, n_stations))
    onehot[np.arange(U), stations] = 1.0
    own = last_own / slots
    others = (last_aggregate[None, :] - last_own) / slots
    need = v_hat.sum(1)
    need = need / need.max() if need.max() > 0 else need
    phase = 2.0 * np.pi * (period % PERIODS_PER_DAY) / PERIODS_PER_DAY
    tod = np.array([np.sin(phase), np.cos(phase)])
    obs = np.concatenate(
        [onehot, np.asarray(battery_left, dtype=np.float64)[:, None], own, others,
         np.broadcast_to(need, (U, N)), np.broadcast_to(tod, (U, 2))],
        axis=1,
    )
    return obs.astype(np.float32)
