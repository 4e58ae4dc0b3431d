"""GAE and advantage standardisation against plain loops."""

import numpy as np
import pytest

from dorl_runtime.coordinator.ppo import gae, standardise


def gae_reference(rewards, values, dones, last_value, gamma, lam):
    """Textbook GAE for one sequence, scalar by scalar."""
    T = len(rewards)
    adv = [0.0] * T
    for t in range(T):
        total, discount = 0.0, 1.0
        for k in range(t, T):
            next_v = last_value if k == T - 1 else values[k + 1]
            nonterminal = 0.0 if dones[k] else 1.0
            delta = rewards[k] + gamma * next_v * nonterminal - values[k]
            total += discount * delta
            if dones[k]:
                break
            discount *= gamma * lam
        adv[t] = total
    return np.array(adv), np.array(adv) + np.array(values)


@pytest.mark.parametrize("gamma, lam", [(0.95, 0.95), (0.99, 1.0), (0.5, 0.0), (1.0, 0.7)])
def test_gae_matches_the_reference_with_episode_ends_inside(gamma, lam):
    rng = np.random.default_rng(0)
    T, B = 11, 5
    r, v = rng.normal(size=(T, B)), rng.normal(size=(T, B))
    d = rng.random((T, B)) < 0.2
    last = rng.normal(size=B)
    adv, ret = gae(r, v, d, last, gamma, lam)
    for b in range(B):
        ra, rr = gae_reference(r[:, b], v[:, b], d[:, b], last[b], gamma, lam)
        np.testing.assert_allclose(adv[:, b], ra, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ret[:, b], rr, rtol=1e-12, atol=1e-12)


def test_gae_with_lambda_one_and_terminal_end_is_the_discounted_return_minus_value():
    r = np.array([1.0, 2.0, 3.0])[:, None]
    v = np.array([0.5, -1.0, 2.0])[:, None]
    d = np.array([False, False, True])[:, None]
    adv, ret = gae(r, v, d, np.array([100.0]), 0.9, 1.0)  # last value ignored: the episode ended
    g = [1 + 0.9 * 2 + 0.81 * 3, 2 + 0.9 * 3, 3.0]
    np.testing.assert_allclose(ret[:, 0], g)
    np.testing.assert_allclose(adv[:, 0], np.array(g) - v[:, 0])


def test_gae_broadcasts_over_env_and_agent_axes():
    rng = np.random.default_rng(1)
    r, v = rng.normal(size=(4, 3, 2)), rng.normal(size=(4, 3, 2))
    d = np.zeros((4, 3, 2), bool)
    d[-1] = True
    adv, _ = gae(r, v, d, np.zeros((3, 2)), 0.95, 0.95)
    for e in range(3):
        for u in range(2):
            ra, _ = gae_reference(r[:, e, u], v[:, e, u], d[:, e, u], 0.0, 0.95, 0.95)
            np.testing.assert_allclose(adv[:, e, u], ra, atol=1e-12)


def test_standardise():
    x = np.array([1.0, 2.0, 3.0, 6.0])
    z = standardise(x)
    assert abs(z.mean()) < 1e-12
    np.testing.assert_allclose(z, (x - x.mean()) / (x.std() + 1e-5))
