"""The convergence episode of a training curve."""

import numpy as np

from dorl_runtime.coordinator.trainer import convergence_episode


def test_a_noisy_step_converges_where_it_steps():
    rng = np.random.default_rng(0)
    ep = np.arange(8, 5001, 8)
    level = np.where(ep < 1900, 0.0, 1.0)
    conv = convergence_episode(ep, level + rng.normal(0, 0.3, len(ep)))
    assert 1900 <= conv <= 2150  # the smoothing window (250 episodes) delays it a little


def test_a_flat_or_falling_curve_never_converges():
    ep = np.arange(8, 2001, 8)
    assert convergence_episode(ep, np.zeros(len(ep))) is None
    assert convergence_episode(ep, -ep / 1000.0) is None
