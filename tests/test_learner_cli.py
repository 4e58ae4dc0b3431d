"""`dorl train` and `dorl evaluate` through a real subprocess, tiny sizes."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from cli_helpers import dorl

from dorl_runtime.coordinator.trainer import load_checkpoint

TINY = ["--drones", "3", "--periods", "2", "--set", "plans.per_group=4"]
TINY_LEARNER = ["--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
                "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1"]


def assert_one_clear_line(proc, *words):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    err = [l for l in proc.stderr.splitlines() if l.startswith("dorl: error:")]
    assert err, proc.stderr
    for w in words:
        assert w in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    proc = dorl("train", "--method", "do-rl", "--episodes", "4", "--seed", "3", "--out", str(out),
                "--selector", "sequential-greedy", "--no-progress", "--json", *TINY, *TINY_LEARNER)
    return out, json.loads(proc.stdout)


def test_train_writes_logs_checkpoint_and_policy(run_dir):
    out, summary = run_dir
    assert summary["episodes"] == 4 and not summary["stopped_early"]
    for f in ("checkpoint.pt", "policy.npz", "train.csv", "eval.csv", "run.json"):
        assert (out / f).is_file(), f
    assert list((out / "tb").iterdir()), "TensorBoard events"
    with (out / "train.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [2, 4]
    assert set(summary["eval"]) >= {"overall", "efficiency", "energy"}


def test_train_refuses_to_overwrite_and_resumes(run_dir, tmp_path):
    out, _ = run_dir
    again = dorl("train", "--episodes", "4", "--out", str(out), *TINY, *TINY_LEARNER, "--no-progress", check=False)
    assert_one_clear_line(again, "already holds a run", "--resume")
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in out.iterdir():
        if f.is_file():
            (copy / f.name).write_bytes(f.read_bytes())
    proc = dorl("train", "--episodes", "6", "--seed", "3", "--out", str(copy), "--resume", "--selector",
                "sequential-greedy", "--no-progress", "--json", *TINY, *TINY_LEARNER)
    assert json.loads(proc.stdout)["episodes"] == 6
    other = dorl("train", "--episodes", "8", "--seed", "4", "--out", str(copy), "--resume", "--selector",
                 "sequential-greedy", "--no-progress", *TINY, *TINY_LEARNER, check=False)
    assert_one_clear_line(other, "other settings", "seed")


def test_evaluate_prints_the_same_numbers_as_the_training_evaluation(run_dir):
    out, _ = run_dir
    proc = dorl("evaluate", "--method", "do-rl", "--checkpoint", str(out), "--seeds", "2", "--selector",
                "sequential-greedy", "--json", *TINY)
    data = json.loads(proc.stdout)
    assert set(data) == {"method", "seeds", "metrics"} and data["method"] == "do-rl" and data["seeds"] == 2
    names = ("efficiency", "accuracy", "mismatch", "energy", "overall", "coverage", "battery_left")
    assert set(data["metrics"]) == set(names)
    with (out / "eval.csv").open() as f:
        last = list(csv.DictReader(f))[-1]
    for m in names:
        assert data["metrics"][m]["mean"] == pytest.approx(float(last[f"{m}_mean"]), rel=1e-12)
        assert data["metrics"][m]["std"] == pytest.approx(float(last[f"{m}_std"]), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("method", ["greedy", "epos", "do-rl"])
def test_every_method_runs_end_to_end_on_a_tiny_scenario(method):
    # do-rl without --checkpoint: the policy shipped with the package
    data = json.loads(dorl("evaluate", "--method", method, "--seeds", "2", "--json", "--drones", "4",
                           "--periods", "2").stdout)
    assert data["seeds"] == 2
    m = data["metrics"]
    assert 0 < m["efficiency"]["mean"] and 0 < m["energy"]["mean"] <= 0.75
    assert m["battery_left"]["mean"] == pytest.approx(1 - m["energy"]["mean"])
    assert np.isfinite(m["overall"]["mean"])


def test_evaluate_table_lists_every_metric():
    out = dorl("evaluate", "--method", "greedy", "--seeds", "2", "--drones", "3", "--periods", "2").stdout
    for m in ("efficiency", "accuracy", "mismatch", "energy", "overall", "coverage", "battery_left", "±"):
        assert m in out


def test_bad_input_is_one_clear_line(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    assert_one_clear_line(dorl("evaluate", "--method", "do-rl", "--checkpoint", str(bad), *TINY, check=False),
                          "bad.npz", "not a readable policy")
    assert_one_clear_line(dorl("evaluate", "--method", "do-rl", "--checkpoint", str(tmp_path / "x.pt"), check=False),
                          "training checkpoint", "policy.npz")
    assert_one_clear_line(dorl("evaluate", "--method", "nope", check=False), "unknown method", "do-rl")
    assert_one_clear_line(dorl("evaluate", "--method", "greedy", "--checkpoint", str(bad), check=False),
                          "does not learn")
    assert_one_clear_line(dorl("train", "--set", "learner.clip=2", "--out", str(tmp_path / "r"), check=False),
                          "clip", "2", "less than 1")
    cfg = tmp_path / "c.toml"
    cfg.write_text("drones = 3\n[learner]\nepochs = 0\n")
    assert_one_clear_line(dorl("train", "--config", str(cfg), "--out", str(tmp_path / "r"), check=False),
                          "c.toml", "epochs", "greater than or equal to 1")


def test_first_ctrl_c_stops_at_an_update_boundary_with_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dorl_runtime", "train", "--episodes", "100000", "--out", str(out), "--selector",
         "sequential-greedy", "--no-progress", *TINY, *TINY_LEARNER, "--set", "learner.workers=2",
         "--set", "learner.eval_interval=0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "train.csv").exists() or len((out / "train.csv").read_text().splitlines()) < 3:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "training did not start"
            time.sleep(0.2)
        # as a terminal's Ctrl-C: to the whole process group, workers included (they ignore it)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    with (out / "train.csv").open() as f:
        last = int(list(csv.DictReader(f))[-1]["episode"])
    assert load_checkpoint(out)["episode"] == last
