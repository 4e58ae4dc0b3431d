"""The learner configuration: the paper's values, MAPPO's elsewhere, and clear refusals."""

import pytest

from dorl_runtime.config import ConfigError, describe_fields
from dorl_runtime.coordinator.learner_config import LearnerConfig, build_learner_config, learner_overrides


def test_defaults_are_the_papers_and_mappos():
    c = LearnerConfig()
    # §6.1
    assert (c.clip, c.gamma, c.minibatch, c.hidden, c.layers, c.episodes) == (0.2, 0.95, 64, 64, 2, 5000)
    # MAPPO reference (onpolicy/config.py)
    assert (c.lr, c.critic_lr, c.adam_eps, c.gae_lambda, c.entropy_coef, c.value_coef) == (5e-4, 5e-4, 1e-5, 0.95, 0.01, 1.0)
    assert (c.max_grad_norm, c.huber_delta, c.value_norm, c.value_norm_beta, c.chunk_length) == (10.0, 10.0, "running", 0.99999, 10)


def test_every_field_is_documented():
    rows = describe_fields(LearnerConfig)
    assert len(rows) > 25 and all(desc for _, _, desc in rows), [n for n, _, d in rows if not d]


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("clip", 1.5, ["clip", "1.5", "less than 1"]),
        ("gamma", -0.1, ["gamma", "-0.1", "greater than or equal to 0"]),
        ("minibatch", 0, ["minibatch", "0", "greater than or equal to 1"]),
        ("value_norm", "popart", ["value_norm", "popart", "'running' or 'none'"]),
        ("lr", 0, ["lr", "greater than 0"]),
    ],
)
def test_bad_values_name_the_field_the_value_and_the_range(field, value, words):
    with pytest.raises(ConfigError) as err:
        build_learner_config({field: value}, "run.toml")
    msg = str(err.value)
    assert "learner configuration (run.toml)" in msg
    for w in words:
        assert w in msg, msg


def test_unknown_fields_are_refused():
    with pytest.raises(ConfigError, match="unknown field"):
        build_learner_config({"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="epoch: unknown field"):
        learner_overrides(LearnerConfig(), {"epoch": 3})


def test_overrides_revalidate():
    c = learner_overrides(LearnerConfig(), {"epochs": 3, "seed": 9})
    assert (c.epochs, c.seed) == (3, 9)
    with pytest.raises(ConfigError, match="epochs"):
        learner_overrides(c, {"epochs": 0})
