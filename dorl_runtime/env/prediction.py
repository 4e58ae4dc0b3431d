"""Prediction of the required values V̂ and the target update (§5.4, SPEC §2).

V̂(t+1)[n, s] = b_n + Σ_k w_{n,k} · X(t−k)[n, s] for k = 0..K−1, where X(t) is what the swarm
knows of period t: the value it observed where it sensed, and its own prediction elsewhere (so
a cell not observed keeps feeding its last prediction forward). The coefficients are fitted per
cell by ordinary least squares on the training split (pooled over the slots of each cell), where
the history is the true V — the "past experienced observations" of the paper.
"""

from __future__ import annotations

import numpy as np


def fit_ols(values: np.ndarray, lags: int) -> np.ndarray:
    """Per-cell OLS coefficients (N, lags + 1) — [bias, w_0 (last period), w_1, ...] —
    fitted on V[t, n, s] of shape (T, N, S)."""
    T, N, S = values.shape
    if T <= lags:
        raise ValueError(f"OLS prediction with {lags} lags needs more than {lags} training periods, got {T}")
    V = values.astype(np.float64)
    coef = np.zeros((N, lags + 1))
    for n in range(N):
        y = V[lags:, n, :].ravel()
        X = np.ones((len(y), lags + 1))
        for k in range(lags):
            X[:, k + 1] = V[lags - 1 - k : T - 1 - k, n, :].ravel()
        coef[n], *_ = np.linalg.lstsq(X, y, rcond=None)
    return coef


def predict(coef: np.ndarray, history: np.ndarray) -> np.ndarray:
    """V̂ for the next period from `history` (K, N, S), newest first; clipped at 0 (counts)."""
    lags = coef.shape[1] - 1
    out = np.broadcast_to(coef[:, :1], history.shape[1:]).copy()
    for k in range(lags):
        out += coef[:, k + 1 : k + 2] * history[k]
    return np.maximum(out, 0.0)


def threshold(v_hat: np.ndarray, drones: int, cells: int) -> float:
    """v̄: the 100·(1 − U/N)-th percentile of V̂ (0th when there are more drones than cells)."""
    q = 100.0 * max(0.0, 1.0 - drones / cells)
    return float(np.percentile(v_hat, q))


def update_target(target: np.ndarray, observed: np.ndarray, sensed: np.ndarray, v_bar: float) -> np.ndarray:
    """Eq. 10: r := 0 where a drone sensed (p > 0) and observed a value below v̄; else unchanged."""
    out = target.copy()
    out[(sensed > 0) & (observed < v_bar)] = 0
    return out


class Predictor:
    """Rolling V̂ for one episode: keeps the last K periods of what the swarm knows."""

    def __init__(self, coef: np.ndarray, seed_history: np.ndarray) -> None:
        self.coef = coef
        self.history = np.asarray(seed_history, dtype=np.float64).copy()  # (K, N, S), newest first
        self.current = predict(coef, self.history)

    def observe(self, observed: np.ndarray, sensed: np.ndarray) -> np.ndarray:
        """Record a period (true values where sensed) and return V̂ for the next period."""
        known = np.where(sensed > 0, observed, self.current)
        self.history = np.concatenate([known[None], self.history[:-1]], axis=0)
        nxt = predict(self.coef, self.history)
        # SPEC: cells not observed keep their last prediction.
        self.current = np.where(sensed > 0, nxt, self.current)
        return self.current
