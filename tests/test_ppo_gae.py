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


def test_masked_gae_skips_padded_steps_as_if_only_time_passed():
    # GAE over the real steps alone, each bootstrapping from the next real step discounted by
    # γ^(1 + padded steps in between), λ counted per real step
    rng = np.random.default_rng(2)
    T, B, gamma, lam = 12, 4, 0.9, 0.8
    real = rng.random((T, B)) < 0.6
    real[0] = True
    r = rng.normal(size=(T, B)) * real
    v = rng.normal(size=(T, B))
    d = np.zeros((T, B), bool)
    d[-1] = True
    d[5, 1] = True  # an episode end inside (at a real or a padded step)
    adv, ret = gae(r, v, d, np.zeros(B), gamma, lam, mask=real.astype(np.float32))
    for b in range(B):
        want = np.zeros(T)
        for t in np.flatnonzero(real[:, b]):
            total, weight, k = 0.0, 1.0, t
            while True:  # the λ-return as a sum of discounted TD errors along the real steps
                nxt, disc, ended = k + 1, gamma, bool(d[k, b])
                while not ended and nxt < T and not real[nxt, b]:
                    ended = bool(d[nxt, b])
                    disc *= gamma
                    nxt += 1
                boot = 0.0 if ended or nxt >= T else v[nxt, b]
                total += weight * (r[k, b] + disc * boot - v[k, b])
                if ended or nxt >= T:
                    break
                weight *= disc * lam
                k = nxt
            want[t] = total
        np.testing.assert_allclose(adv[:, b], want, atol=1e-12)
        assert np.all(adv[~real[:, b], b] == 0)
    np.testing.assert_allclose(ret, adv + v)


def test_masked_gae_with_an_all_ones_mask_is_the_plain_one_bit_for_bit():
    rng = np.random.default_rng(3)
    r, v = rng.normal(size=(9, 3)), rng.normal(size=(9, 3))
    d = rng.random((9, 3)) < 0.2
    plain = gae(r, v, d, np.zeros(3), 0.95, 0.95)
    masked = gae(r, v, d, np.zeros(3), 0.95, 0.95, mask=np.ones((9, 3), np.float32))
    assert all(np.array_equal(a, b) for a, b in zip(plain, masked))


def test_a_reward_on_a_padded_step_is_refused():
    with pytest.raises(ValueError, match="padded"):
        gae(np.ones((3, 1)), np.zeros((3, 1)), np.zeros((3, 1), bool), np.zeros(1), 0.9, 0.9,
            mask=np.array([[1.0], [0.0], [1.0]]))


def test_masked_standardise_uses_the_real_entries_only():
    x = np.array([1.0, 2.0, 100.0, 3.0, 6.0])
    m = np.array([1, 1, 0, 1, 1], np.float32)
    z = standardise(x, mask=m)
    real = x[m > 0]
    np.testing.assert_allclose(z[m > 0], (real - real.mean()) / (real.std() + 1e-5))
    assert z[2] == 0.0
    assert np.array_equal(standardise(x, mask=np.ones(5)), standardise(x))
