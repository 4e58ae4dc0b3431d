"""Checkpoints: an interrupted and resumed run equals an uninterrupted one, bit for bit;
damaged or foreign checkpoints are refused with the reason."""

import csv

import numpy as np
import pytest
import torch

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.trainer import TIMING_COLUMNS, CheckpointError, load_checkpoint
from dorl_runtime.methods.do_rl import build_trainer as build_do_rl_trainer

SCEN = ScenarioConfig(drones=3, periods=3, plans={"per_group": 6}, seed=4)
LEARN = LearnerConfig(episodes=8, envs=2, workers=0, epochs=2, minibatch=3, hidden=8, eval_interval=4,
                      eval_episodes=2, checkpoint_interval=4, seed=7)


def synthetic_values(periods=30, cells=64, slots=30, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(periods)[:, None, None]
    n = np.arange(cells)[None, :, None]
    base = 2 + 20 * (n == (t // 4) % cells) + 5 * ((n % 7) == 0)
    return rng.poisson(base * np.ones((1, 1, slots))).astype(np.int32)


V = synthetic_values()


def train(out, learner=LEARN, resume=False, scen=SCEN, on_update=None):
    trainer = build_do_rl_trainer(scen, learner, V, out, selector="sequential-greedy", resume=resume, tensorboard=False)
    try:
        trainer.train(on_update)
        return {k: v.clone() for k, v in trainer.learner.actor.state_dict().items()}, trainer.learner.state_dict()
    finally:
        trainer.close()


def rows(path, drop=TIMING_COLUMNS):
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def assert_same_state(a, b):
    for net in ("actor", "critic"):
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), f"{net}.{k} differs"
    assert a["value_norm"] == b["value_norm"]
    for opt in ("actor_opt", "critic_opt"):
        for i, st in a[opt]["state"].items():
            for k, v in st.items():
                assert torch.equal(v, b[opt]["state"][i][k]), f"{opt} state {i}.{k} differs"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    actor, state = train(out)
    return out, actor, state


def test_resume_after_a_clean_stop_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    out, _, full = uninterrupted
    # GIVEN a run stopped at episode 4 (its checkpoint)
    train(tmp_path, LEARN.model_copy(update={"episodes": 4}))
    assert load_checkpoint(tmp_path)["episode"] == 4
    # WHEN it is resumed to episode 8
    _, resumed = train(tmp_path, resume=True)
    # THEN networks, optimisers, value normaliser and logs are exactly the uninterrupted run's
    assert_same_state(full, resumed)
    assert rows(tmp_path / "train.csv") == rows(out / "train.csv")
    assert rows(tmp_path / "eval.csv") == rows(out / "eval.csv")


def test_resume_after_a_crash_between_checkpoints_drops_the_orphan_rows(uninterrupted, tmp_path):
    out, _, full = uninterrupted

    def crash(row):
        if row["episode"] == 6:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        train(tmp_path, on_update=crash)
    assert [int(r["episode"]) for r in rows(tmp_path / "train.csv")] == [2, 4, 6]
    _, resumed = train(tmp_path, resume=True)
    assert_same_state(full, resumed)
    assert rows(tmp_path / "train.csv") == rows(out / "train.csv")
    assert rows(tmp_path / "eval.csv") == rows(out / "eval.csv")


def test_worker_processes_change_nothing(uninterrupted, tmp_path):
    _, _, full = uninterrupted
    _, state = train(tmp_path, LEARN.model_copy(update={"workers": 2}))
    assert_same_state(full, state)


def test_checkpoint_is_written_atomically(uninterrupted):
    out, _, _ = uninterrupted
    assert (out / "checkpoint.pt").is_file() and (out / "policy.npz").is_file()
    assert not list(out.glob("*.tmp"))


def test_bad_checkpoints_are_refused_with_the_reason(uninterrupted, tmp_path):
    out, _, _ = uninterrupted
    with pytest.raises(CheckpointError, match="no checkpoint there"):
        load_checkpoint(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="not a readable training checkpoint"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="not a readable training checkpoint"):
        load_checkpoint(out / "policy.npz")
    torch.save({"format": "something-else"}, tmp_path / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="not a dorl training checkpoint"):
        load_checkpoint(tmp_path)


def test_resume_refuses_other_settings_or_another_scenario(uninterrupted, tmp_path):
    out, _, _ = uninterrupted
    copy = tmp_path / "run"
    copy.mkdir()
    (copy / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    with pytest.raises(CheckpointError, match=r"other settings \(gamma: checkpoint 0.95, now 0.9\)"):
        train(copy, LEARN.model_copy(update={"gamma": 0.9, "episodes": 10}), resume=True)
    with pytest.raises(CheckpointError, match="different environment.*scenario"):
        train(copy, LEARN.model_copy(update={"episodes": 10}), resume=True, scen=SCEN.model_copy(update={"seed": 5}))
    with pytest.raises(CheckpointError, match="already at episode 8"):
        train(copy, LEARN.model_copy(update={"episodes": 6}), resume=True)


def test_a_write_that_fails_midway_leaves_the_previous_checkpoint(uninterrupted, tmp_path, monkeypatch):
    out, _, _ = uninterrupted
    copy = tmp_path / "run"
    copy.mkdir()
    (copy / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    trainer = build_do_rl_trainer(SCEN, LEARN.model_copy(update={"episodes": 10}), V, copy,
                                  selector="sequential-greedy", resume=True, tensorboard=False)
    try:
        def half_then_fail(obj, f):
            f.write(b"half a checkpoint")
            raise OSError("disk full")

        monkeypatch.setattr(torch, "save", half_then_fail)
        trainer.episode = 99
        with pytest.raises(OSError, match="disk full"):
            trainer.save_checkpoint()
    finally:
        trainer.close()
    assert load_checkpoint(copy)["episode"] == 8
    assert not list(copy.glob("*.tmp"))
