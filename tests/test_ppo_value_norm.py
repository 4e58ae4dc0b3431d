"""Running value normalisation (MAPPO's ValueNorm) against a plain loop."""

import numpy as np
import pytest

from dorl_runtime.coordinator.ppo import IdentityNorm, RunningNorm


def reference_stats(batches, beta, eps=1e-5, var_floor=1e-2):
    """Weighted average of batch means: batch i of k gets weight beta^(k-1-i)·(1-beta)."""
    k = len(batches)
    w = np.array([beta ** (k - 1 - i) * (1 - beta) for i in range(k)])
    debias = max(w.sum(), eps)
    mean = sum(wi * np.mean(b) for wi, b in zip(w, batches)) / debias
    mean_sq = sum(wi * np.mean(np.square(b)) for wi, b in zip(w, batches)) / debias
    return mean, np.sqrt(max(mean_sq - mean**2, var_floor))


@pytest.mark.parametrize("beta", [0.99999, 0.9, 0.5])
def test_running_norm_matches_the_weighted_reference(beta):
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0 + i, 2.0, size=rng.integers(5, 40)) for i in range(12)]
    norm = RunningNorm(beta=beta)
    for b in batches:
        norm = norm.update(b)
    mean, std = norm.stats()
    ref_mean, ref_std = reference_stats(batches, beta)
    assert mean == pytest.approx(ref_mean, rel=1e-9)
    assert std == pytest.approx(ref_std, rel=1e-9)


def test_with_beta_near_one_it_is_the_average_of_batch_means():
    rng = np.random.default_rng(2)
    batches = [rng.normal(-4.0, 0.5, size=64) for _ in range(5)]
    norm = RunningNorm()
    for b in batches:
        norm = norm.update(b)
    mean, _ = norm.stats()
    assert mean == pytest.approx(np.mean([b.mean() for b in batches]), rel=1e-4)


def test_normalize_denormalize_round_trip_and_variance_floor():
    norm = RunningNorm(beta=0.9).update(np.full(10, 5.0))  # zero variance → floor 1e-2
    mean, std = norm.stats()
    assert mean == pytest.approx(5.0) and std == pytest.approx(0.1)
    x = np.array([4.0, 5.0, 7.5])
    np.testing.assert_allclose(norm.denormalize(norm.normalize(x)), x)
    np.testing.assert_allclose(norm.normalize(x), (x - 5.0) / 0.1)


def test_before_any_update_it_does_nothing_harmful():
    mean, std = RunningNorm().stats()
    assert mean == 0.0 and std == pytest.approx(0.1)
    assert IdentityNorm().normalize(3.0) == 3.0 and IdentityNorm().update(np.ones(2)).denormalize(2.0) == 2.0


def test_update_is_pure():
    a = RunningNorm()
    b = a.update(np.ones(3))
    assert a.debias == 0.0 and b.debias > 0.0
