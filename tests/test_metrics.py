"""§3.2 metrics, prediction and target update against hand-computed values."""

import math

import numpy as np
import pytest

from dorl_runtime.config import RewardConfig
from dorl_runtime.env import metrics, prediction


P = np.array([[1, 0], [2, 0]])
V = np.array([[4.0, 1.0], [3.0, 0.0]])


def test_efficiency_counts_oversensing():
    # v = [[4,0],[6,0]]: Σv = 10, ΣV = 8
    assert metrics.efficiency(P, V) == pytest.approx(10 / 8)
    assert metrics.coverage(P, V) == pytest.approx(7 / 8)


def test_accuracy_and_mismatch():
    # v − V = [[0,-1],[3,0]] → Σ² = 10, N·S = 4
    assert metrics.sensing_mismatch(P, V) == pytest.approx(math.sqrt(10 / 4))
    assert metrics.accuracy(P, V) == pytest.approx(math.sqrt(4 / 10))
    assert metrics.accuracy(np.ones_like(P), V) == math.inf


def test_overall_and_rewards():
    w = RewardConfig()
    m = metrics.period_metrics(P, V, np.array([0.2, 0.4]), w)
    assert m.overall == pytest.approx(10 / 8 + math.sqrt(0.4) - 0.3)
    assert m.battery_left == pytest.approx(0.7)
    r = metrics.drone_rewards(P, V, np.array([0.2, 0.4]), RewardConfig(alpha3=2.0, credit="shared"))
    assert r == pytest.approx([10 / 8 + math.sqrt(0.4) - 0.4, 10 / 8 + math.sqrt(0.4) - 0.8])


def test_difference_rewards_pay_each_drone_for_its_own_sensing():
    # 3 cells × 1 slot: drone 0 senses cell 0 (V = 3), drone 1 cell 1 (V = 1), cell 2 (V = 2) unseen
    V2 = np.array([[3.0], [1.0], [2.0]])
    P2 = np.array([[1], [1], [0]])
    own = [np.array([0]), np.array([1])]
    w = RewardConfig(credit="difference")
    r = metrics.drone_rewards(P2, V2, np.array([0.5, 0.5]), w, own)
    team = 4 / 6 + math.sqrt(3 / 4)
    # without drone 0: v = [0, 1, 0]; without drone 1: v = [3, 0, 0]
    assert r[0] == pytest.approx(2 * (team - (1 / 6 + math.sqrt(3 / 13))) - 0.5)
    assert r[1] == pytest.approx(2 * (team - (3 / 6 + math.sqrt(3 / 5))) - 0.5)
    assert r[0] > r[1]  # the drone on the busier cell earns more, at the same energy
    # Eff is additive over drones: with α2 = 0 the rewards' mean is exactly the team's Eq. 7
    w0 = RewardConfig(alpha2=0.0, credit="difference")
    r0 = metrics.drone_rewards(P2, V2, np.array([0.2, 0.6]), w0, own)
    assert r0.mean() == pytest.approx(metrics.period_metrics(P2, V2, np.array([0.2, 0.6]), w0).overall)
    # a drone process alone: its own plan and U, the same number
    alone = metrics.drone_rewards(P2, V2, np.array([0.5]), w, [own[1]], drones=2)
    assert alone == pytest.approx([r[1]])
    with pytest.raises(ValueError, match="own plan"):
        metrics.drone_rewards(P2, V2, np.array([0.5, 0.5]), w)


def test_energy_per_station():
    e = metrics.energy_per_station(np.array([1, 1, 0]), np.array([0.5, 0.25, 0.1]), 3, 1000.0)
    assert list(e) == pytest.approx([100.0, 750.0, 0.0])


def test_ols_recovers_a_linear_process():
    rng = np.random.default_rng(0)
    T, N, S = 60, 3, 30
    V = np.zeros((T, N, S))
    V[:2] = rng.random((2, N, S)) * 10
    for t in range(2, T):
        V[t] = 1.0 + 0.6 * V[t - 1] + 0.3 * V[t - 2]
    coef = prediction.fit_ols(V, lags=2)
    assert coef[:, 0] == pytest.approx([1.0] * N, abs=1e-6)
    assert coef[:, 1] == pytest.approx([0.6] * N, abs=1e-6)
    assert coef[:, 2] == pytest.approx([0.3] * N, abs=1e-6)
    hist = np.stack([V[T - 1], V[T - 2]])
    assert prediction.predict(coef, hist) == pytest.approx(1 + 0.6 * V[T - 1] + 0.3 * V[T - 2])


def test_unobserved_cells_keep_their_prediction():
    coef = np.array([[0.0, 1.0]])  # V̂(t+1) = X(t)
    pred = prediction.Predictor(coef, np.full((1, 1, 2), 5.0))
    nxt = pred.observe(observed=np.array([[9.0, 1.0]]), sensed=np.array([[1, 0]]))
    assert list(nxt[0]) == [9.0, 5.0]


def test_percentile_threshold_and_target_update():
    v_hat = np.arange(100.0).reshape(10, 10)
    assert prediction.threshold(v_hat, drones=25, cells=100) == pytest.approx(np.percentile(v_hat, 75))
    assert prediction.threshold(v_hat, drones=200, cells=100) == pytest.approx(0.0)
    r = np.ones((2, 2), dtype=np.int8)
    obs = np.array([[1.0, 10.0], [1.0, 10.0]])
    sensed = np.array([[1, 1], [0, 0]])
    assert prediction.update_target(r, obs, sensed, v_bar=5.0).tolist() == [[0, 1], [1, 1]]
