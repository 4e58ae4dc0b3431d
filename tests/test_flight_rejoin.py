"""A drone back mid-episode, with real processes — a router, the world service and 4 epos drones
flying 3 periods with a 1 s Zenoh lease: drone 1 frozen (SIGSTOP) as period 1 of episode 0
begins, past its lease, and thawed (SIGCONT) as period 2 begins, while the survivors still fly
episode 0.

The survivors narrow each episode's runs to the drones alive at its start, less every departure
since, so the thawed drone's token coming back puts it into none of their runs; it finds itself
behind, abandons episode 0 and flies again from episode 1's start (agent/flight.py).
"""

from __future__ import annotations

import json

import pytest

from cli_helpers import dorl
from dorl_runtime.config import apply_overrides, load_config
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.methods.evaluation import EvalRequest
from dorl_runtime.methods.registry import evaluate

pytestmark = pytest.mark.timeout(300)
DRONES, PERIODS = 4, 3
PLAN = """
    [[fault]]
    action = "freeze"
    episode = 0
    at_period = 1
    agents = [1]
    [[fault]]
    action = "unfreeze"
    episode = 0
    at_period = 2
    agents = [1]
"""


def seed_metrics(method: str, seed: int) -> dict[str, float]:
    """One seed's metrics as `dorl evaluate` computes them (in-process, the same World)."""
    cfg = apply_overrides(load_config(None), [f"drones={DRONES}", f"periods={PERIODS}"])
    out = evaluate(method, EvalRequest(cfg=cfg, values=load_testbed(cfg.testbed).values, seeds=(seed,)))
    return {name: m["mean"] for name, m in out["metrics"].items()}


def test_a_drone_thawed_mid_episode_stalls_nobody_and_flies_the_next_episode_as_if_nothing_happened(tmp_path):
    # GIVEN drone 1 frozen past its lease in episode 0 and thawed while the survivors fly on
    path = tmp_path / "plan.toml"
    path.write_text(PLAN)
    proc = dorl("swarm", "fly", "--agents", str(DRONES), "--method", "epos", "--periods", str(PERIODS),
                "--seeds", "2", "--lease-ms", "1000", "--faults", str(path), "--json", timeout=280)
    report = json.loads(proc.stdout)
    freeze, thaw = report["faults"]
    assert freeze["applied"] and thaw["applied"] and thaw["landed_episode"] == 0 and thaw["landed_period"] == 2
    assert freeze["undone"] and freeze["undone_episode"] == 0
    first, second = report["episodes"]
    # THEN episode 0 ends with the survivors, each period closed as soon as they had flown: the
    # thawed drone was in none of their runs (no selection or observation run timed out anywhere)
    assert first["closed_by"] == ["all-flew", "survivors-flew", "survivors-flew"]
    assert sorted(first["missing"]) == ["1", "2"] and all(list(m) == ["1"] for m in first["missing"].values())
    assert report["timeouts"] == {}, report["timeouts"]
    # AND episode 1 has every drone again, from its start
    assert second["closed_by"] == ["all-flew"] * PERIODS and second["missing"] == {}
    assert second["accounts"] == list(range(DRONES)) and second["refused"] == {}
    # AND nothing of episode 0 persisted: episode 1 is the fault-free episode of seed 1, to the last bit
    assert second["metrics"] == seed_metrics("epos", second["seed"])
