"""§3.2 metrics, prediction and target update against hand-computed values."""

import math

import numpy as np
import pytest

from dorl_runtime.config import RewardConfig
from dorl_runtime.env import metrics, prediction


P = np.array([[1, 0], [2, 0]])
V = np.array([[4.0, 1.0], [3.0, 0.0]])


def test_efficiency_counts_a_cell_minute_once_by_default():
    # cell 1, minute 0 is sensed by 2 drones: its 3 vehicles are detected once, v = [[4,0],[3,0]]
    assert metrics.efficiency(P, V) == pytest.approx(7 / 8)
    assert metrics.coverage(P, V) == pytest.approx(7 / 8)
    assert metrics.efficiency(3 * np.ones_like(P), V) == pytest.approx(1.0)  # never above 1


def test_efficiency_counts_oversensing_under_count():
    # the literal reading: v = p·V = [[4,0],[6,0]], Σv = 10, ΣV = 8
    assert metrics.efficiency(P, V, "count") == pytest.approx(10 / 8)
    with pytest.raises(ValueError, match="over_sensing"):
        metrics.efficiency(P, V, "twice")


def test_accuracy_and_mismatch():
    # once: v − V = [[0,-1],[0,0]] → Σ² = 1, N·S = 4
    assert metrics.sensing_mismatch(P, V) == pytest.approx(math.sqrt(1 / 4))
    assert metrics.accuracy(P, V) == pytest.approx(2.0)
    # count: v − V = [[0,-1],[3,0]] → Σ² = 10
    assert metrics.sensing_mismatch(P, V, "count") == pytest.approx(math.sqrt(10 / 4))
    assert metrics.accuracy(P, V, "count") == pytest.approx(math.sqrt(4 / 10))
    assert metrics.accuracy(np.ones_like(P), V) == math.inf
    assert metrics.accuracy(np.ones_like(P), V, "count") == math.inf


def test_overall_and_rewards():
    w = RewardConfig()
    assert w.over_sensing == "once"
    m = metrics.period_metrics(P, V, np.array([0.2, 0.4]), w)
    assert m.overall == pytest.approx(7 / 8 + 2.0 - 0.3)
    assert (m.efficiency, m.mismatch) == pytest.approx((7 / 8, 0.5))
    mc = metrics.period_metrics(P, V, np.array([0.2, 0.4]), RewardConfig(over_sensing="count"))
    assert mc.overall == pytest.approx(10 / 8 + math.sqrt(0.4) - 0.3)
    assert mc.coverage == m.coverage == pytest.approx(7 / 8)
    assert m.battery_left == pytest.approx(0.7)
    r = metrics.drone_rewards(P, V, np.array([0.2, 0.4]),
                              RewardConfig(alpha3=2.0, credit="shared", over_sensing="count"))
    assert r == pytest.approx([10 / 8 + math.sqrt(0.4) - 0.4, 10 / 8 + math.sqrt(0.4) - 0.8])
    r = metrics.drone_rewards(P, V, np.array([0.2, 0.4]), RewardConfig(alpha3=2.0, credit="shared"))
    assert r == pytest.approx([7 / 8 + 2.0 - 0.4, 7 / 8 + 2.0 - 0.8])


def test_difference_rewards_credit_no_one_for_a_shared_cell_minute():
    # 2 cells × 1 slot: drones 0 and 1 both sense cell 0 (V = 3), cell 1 (V = 1) unseen
    V2 = np.array([[3.0], [1.0]])
    P2 = np.array([[2], [0]])
    own = [np.array([0]), np.array([0])]
    w = RewardConfig(alpha2=0.0, credit="difference")
    # once: without either drone the other still sees cell 0, so neither adds anything
    assert metrics.drone_rewards(P2, V2, np.array([0.1, 0.3]), w, own) == pytest.approx([-0.1, -0.3])
    # count: each is paid for its own 3 vehicles, U·(3/4) = 1.5
    wc = RewardConfig(alpha2=0.0, credit="difference", over_sensing="count")
    assert metrics.drone_rewards(P2, V2, np.array([0.1, 0.3]), wc, own) == pytest.approx([1.4, 1.2])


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
    # with no cell-minute shared, Eff is additive over drones: with α2 = 0 the rewards' mean is
    # exactly the team's Eq. 7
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
