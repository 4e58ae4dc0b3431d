"""The MAPPO baseline: the padded timeslot vec env, and train + evaluate end to end (tiny)."""

import json

import numpy as np
import pytest

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.mappo import TimeslotVecEnv
from dorl_runtime.coordinator.rollout import VecMultiAgentEnv
from dorl_runtime.env.traffic.testbed import load_testbed
from cli_helpers import dorl

TINY = ["--drones", "3", "--periods", "2"]
TINY_LEARNER = ["--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
                "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1"]


@pytest.fixture(scope="module")
def values():
    return load_testbed("dense").values


def test_episodes_last_exactly_periods_times_minutes_and_rewards_match_the_outcomes(values):
    cfg = ScenarioConfig(drones=4, periods=3)
    env = TimeslotVecEnv(cfg, values, 2)
    assert isinstance(env, VecMultiAgentEnv) and env.horizon == 3 * 30
    env.reset([5, 6])
    rng = np.random.default_rng(0)
    total = np.zeros((2, 4))
    for t in range(env.horizon):
        res = env.step(rng.integers(0, 9, (2, 4)))
        total += res.rewards
        assert res.dones.all() == (t == env.horizon - 1) and res.dones.any() == res.dones.all()
    outcomes = [i["outcomes"] for i in env.last_infos]
    assert all(len(o) == 3 for o in outcomes)
    # the rewards handed out are the periods' rewards, nothing from the padding
    assert total == pytest.approx(np.array([sum(o.rewards for o in oc) for oc in outcomes]))
    assert all(0 <= i["padded_steps"] < env.horizon for i in env.last_infos)


def test_mappo_trains_two_updates_and_evaluates_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = dorl("train", "--method", "mappo", "--episodes", "4", "--seed", "1", "--out", str(out),
                "--no-progress", "--json", *TINY, *TINY_LEARNER)
    summary = json.loads(proc.stdout)
    assert summary["episodes"] == 4 and set(summary["eval"]) >= {"overall", "efficiency"}
    assert (out / "policy.npz").is_file() and (out / "checkpoint.pt").is_file()
    ev = json.loads(dorl("evaluate", "--method", "mappo", "--checkpoint", str(out), "--seeds", "2", "--json",
                         *TINY).stdout)
    assert ev["method"] == "mappo" and ev["seeds"] == 2
    assert set(ev["metrics"]) == {"efficiency", "accuracy", "mismatch", "energy", "overall", "coverage", "battery_left"}
    # the trainer's last evaluation (seeds 0, 1 of the eval split) is what `dorl evaluate` prints
    assert ev["metrics"]["overall"]["mean"] == pytest.approx(summary["eval"]["overall"], abs=1e-9)
    # a do-rl policy is refused with a clear error
    bad = dorl("evaluate", "--method", "do-rl", "--checkpoint", str(out), "--seeds", "1", *TINY, check=False)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
