"""The policy a drone ships: numpy forward == torch forward; policy files and their errors."""

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from dorl_runtime.policy.numpy_policy import (
    NumpyPolicy,
    PolicyFileError,
    PolicyRunner,
    sample_actions,
    save_policy_arrays,
    softmax,
)
from dorl_runtime.coordinator.policy import RecurrentActor, export_policy


def trained_looking_actor(obs_dim=23, agent_ids=0, feature_norm=True, layers=2, seed=0):
    """An actor with large random weights, so the logits are far from uniform."""
    torch.manual_seed(seed)
    actor = RecurrentActor(obs_dim, 9, 16, layers, feature_norm, agent_ids, head_gain=1.0)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    return actor


@pytest.mark.parametrize("agent_ids, feature_norm, layers", [(0, True, 2), (4, True, 2), (0, False, 1), (4, False, 3)])
def test_numpy_probabilities_and_actions_match_torch_over_an_episode(agent_ids, feature_norm, layers):
    U, D, T = 4, 23, 6
    actor = trained_looking_actor(D, agent_ids, feature_norm, layers)
    policy = export_policy(actor)
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(T, 1, U, D)).astype(np.float32)
    with torch.no_grad():
        logits_t, _ = actor(torch.from_numpy(obs), actor.initial_state(U))
    probs_t = softmax(logits_t[:, 0].numpy())
    state = policy.initial_state(U)
    uniforms = rng.random((T, U))
    for t in range(T):
        greedy, probs_n, _ = policy.act(obs[t, 0], state)
        logits_n, state = policy.forward(obs[t, 0], state)
        np.testing.assert_allclose(probs_n, probs_t[t], atol=1e-5)
        np.testing.assert_allclose(softmax(logits_n), probs_t[t], atol=1e-5)
        np.testing.assert_array_equal(greedy, probs_t[t].argmax(-1))
        np.testing.assert_array_equal(sample_actions(probs_n, uniforms[t]), sample_actions(probs_t[t], uniforms[t]))
    assert probs_t.max() > 0.5, "the test actor should be far from uniform"


def test_sample_actions_is_inverse_cdf():
    p = np.array([[0.2, 0.5, 0.3]] * 4)
    np.testing.assert_array_equal(sample_actions(p, np.array([0.0, 0.19, 0.2, 0.999999999])), [0, 0, 1, 2])
    draws = sample_actions(np.tile(p[:1], (20000, 1)), np.random.default_rng(0).random(20000))
    np.testing.assert_allclose(np.bincount(draws) / 20000, p[0], atol=0.01)


def test_runner_carries_the_hidden_state_across_periods():
    actor = trained_looking_actor()
    policy = export_policy(actor)
    obs = np.random.default_rng(0).normal(size=(3, 23)).astype(np.float32)
    runner = PolicyRunner(policy, drones=3)
    runner(obs)
    h1 = runner.state.copy()
    runner(obs)
    assert not np.allclose(h1, runner.state)
    runner.reset()
    assert np.all(runner.state == 0)


def test_policy_file_round_trip(tmp_path):
    policy = export_policy(trained_looking_actor(), {"method": "do-rl", "note": "x"})
    p = policy.save(tmp_path / "sub" / "policy.npz")
    back = NumpyPolicy.load(p)
    assert back.meta["note"] == "x" and back.meta["format"] == "dorl-policy"
    obs = np.ones((2, 23), np.float32)
    np.testing.assert_array_equal(back.forward(obs, back.initial_state(2))[0], policy.forward(obs, policy.initial_state(2))[0])
    assert not list((tmp_path / "sub").glob("*.tmp")), "atomic write leaves no temp file"


def test_bad_policy_files_are_refused_with_the_reason(tmp_path):
    with pytest.raises(PolicyFileError, match="no such policy file"):
        NumpyPolicy.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(PolicyFileError, match="not a readable policy"):
        NumpyPolicy.load(junk)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(PolicyFileError, match="__meta__"):
        NumpyPolicy.load(plain)
    good = export_policy(trained_looking_actor())
    arrays = dict(good.arrays)
    arrays["head.weight"] = arrays["head.weight"][:, :5]
    save_policy_arrays(tmp_path / "shape.npz", arrays, {k: good.meta[k] for k in good.meta if k not in ("format", "version")})
    with pytest.raises(PolicyFileError, match="head.weight.*shape"):
        NumpyPolicy.load(tmp_path / "shape.npz")
    arrays = dict(good.arrays)
    arrays["gru.bias_hh_l1"] = arrays["gru.bias_hh_l1"] * np.nan
    save_policy_arrays(tmp_path / "nan.npz", arrays, dict(good.meta))
    with pytest.raises(PolicyFileError, match="NaN"):
        NumpyPolicy.load(tmp_path / "nan.npz")
    truncated = tmp_path / "trunc.npz"
    good.save(truncated)
    truncated.write_bytes(truncated.read_bytes()[:300])
    with pytest.raises(PolicyFileError, match="not a readable policy"):
        NumpyPolicy.load(truncated)


def test_policy_refuses_a_scenario_it_cannot_read():
    policy = export_policy(trained_looking_actor(obs_dim=23, agent_ids=4))
    with pytest.raises(PolicyFileError, match="observations of 23 values"):
        policy.check_fits(199, 4)
    with pytest.raises(PolicyFileError, match="ids for 4 drones"):
        policy.check_fits(23, 8)
    policy.check_fits(23, 4)


def test_numpy_policy_module_does_not_import_torch():
    code = ("import sys, dorl_runtime.policy.numpy_policy, dorl_runtime.methods.registry; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0, "agents must run the policy without torch"


def test_the_swarm_orchestrators_do_not_import_torch():
    # `swarm train` and `swarm fly` only start processes; the learner imports torch, they need not
    # (2 s of CPU per command otherwise)
    code = ("import sys, dorl_runtime.cli.swarm_train, dorl_runtime.cli.swarm_fly, dorl_runtime.cli.train, "
            "dorl_runtime.swarm.train, dorl_runtime.swarm.fly, dorl_runtime.coordinator.learner_config; "
            "from dorl_runtime.coordinator.learner_config import CHECKPOINT_FILE; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
