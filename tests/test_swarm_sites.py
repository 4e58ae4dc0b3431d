"""Two sites across a slow link: two Zenoh routers on separate network namespaces joined to each
other, drones split between them on namespaces of their own, the world at site A, a delay on
the link between the sites. The swarm flies `dorl evaluate`'s episode exactly, it trains what
`dorl train` trains with the learner at site B, and the reports show the bytes that crossed
between the sites, as the kernel counted them."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess

import numpy as np
import pytest

from cli_helpers import processes_mentioning

from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.children import dorl_command
from dorl_runtime.swarm.netns import netns_supported
from dorl_runtime.swarm.sites import SitesSpec, fly_two_sites, train_two_sites
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec
from dorl_runtime.swarm.train import TrainSpec

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(os.geteuid() != 0 or not netns_supported(),
                       reason="two sites need network namespaces and veth pairs (root with iproute2)"),
]
SCENARIO = ["--set", "drones=4", "--set", "periods=2", "--set", "testbed=dense"]
# tests/test_swarm_train.py's small run: `dorl train`'s flags, as the learner takes them too
TRAINING = ["--drones", "4", "--periods", "2", "--episodes", "4", "--seed", "0",
            "--set", "learner.envs=2", "--set", "learner.workers=0", "--set", "learner.eval_interval=2",
            "--set", "learner.eval_episodes=2", "--set", "learner.hidden=8", "--set", "learner.epochs=1"]


def _namespaces() -> set[str]:
    try:
        return set(os.listdir("/var/run/netns"))
    except FileNotFoundError:
        return set()


def _left_behind(report: dict) -> set[str]:
    """The namespaces of the report's sites that still exist (other swarms may come and go)."""
    return {ns for site in ("a", "b") for ns in report["sites"][site]["namespaces"]} & _namespaces()


def _evaluate(method: str) -> dict:
    res = subprocess.run(dorl_command("evaluate", "--method", method, "--drones", "4", "--periods", "2",
                                      "--seeds", "1", "--json"), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def flown() -> dict:
    """The report of one EPOS episode flown across the two sites:
    drones 0 and 2 (the tree's root among them) and the world at site A, drones 1 and 3 at site
    B, 20 ms each way on the link between the sites, triggered through router A."""
    spec = SitesSpec(sites=([0, 2], [1, 3]), seeds=[0], method="epos", delay_ms=20.0,
                     agent_args=["--method", "epos", *SCENARIO], world_args=[*SCENARIO, "--set", "split=eval"])
    return asyncio.run(fly_two_sites(spec))


def test_a_swarm_across_two_sites_flies_the_evaluate_episode(flown):
    # GIVEN / WHEN the swarm of `flown` flies one episode
    report = flown
    # THEN it is the in-process episode, to the last bit
    assert report["metrics"] == _evaluate("epos")["metrics"]
    assert report["drones"] == 4 and report["timeouts"] == {}
    assert not any(report["episodes"][0]["missing"].values())
    # AND the traffic between the sites was counted on the link, both ways, delayed
    link = report["sites"]["link"]
    assert link["shaped_by"] in ("netem", "relay") and link["delay_ms"] == 20.0
    assert link["a_to_b"] > 0 and link["b_to_a"] > 0 and link["total"] == link["a_to_b"] + link["b_to_a"]
    # a message between two drones of one site never crosses it: the link carries less than the
    # drones' own links together (each message crosses two of those)
    wire = report["communication"]["wire_bytes"]
    assert 0 < link["total"] < wire["total"]
    comm = report["communication"]["by_kind"]
    assert comm["epos"]["messages"] > comm["observation"]["messages"] > 0
    # AND nothing is left behind
    assert not _left_behind(report)


def test_a_swarm_across_two_sites_trains_what_dorl_train_trains(tmp_path, flown):
    fly = flown
    # GIVEN the world and drones 0, 2 at site A, the learner and drones 1, 3 at site B, 20 ms each
    # way between them: the transitions of site A's drones and the weights they fly with cross it
    spec = TrainSpec(
        swarm=SwarmSpec(dataset=None, agents=[0, 1, 2, 3], epos=EposConfig(),
                        agent_args=["--method", "do-rl", "--train", *SCENARIO]),
        episodes=4, seed=0, envs=2, mode="sync", world_args=[*SCENARIO, "--set", "split=train"],
        learner_args=[*TRAINING, "--out", str(tmp_path / "sites"), "--sync", "--world-metrics"],
        episode_timeout_s=120.0, version_timeout_s=120.0)
    # WHEN it trains in sync mode, and `dorl train` trains with the same settings
    report = asyncio.run(train_two_sites(spec, sites=([0, 2], [1, 3]), delay_ms=20.0))
    res = subprocess.run(dorl_command("train", *TRAINING, "--out", str(tmp_path / "train"), "--no-progress"),
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    # THEN the sync guarantee holds across the sites: the same policy, array for array
    got, want = np.load(tmp_path / "sites" / "policy.npz"), np.load(tmp_path / "train" / "policy.npz")
    assert sorted(got.files) == sorted(want.files)
    for name in want.files:
        assert np.array_equal(got[name], want[name]), name
    assert (report["mode"], report["episodes"], report["episodes_flown"], report["updates"]) == ("sync", 4, 4, 2)
    assert report["timeouts"] == {} and report["missing"] == 0 and report["transitions"]["lost"] == 0
    assert {k: report["sites"]["b"][k] for k in ("drones", "world", "learner")} == {
        "drones": [1, 3], "world": False, "learner": True}
    # AND the link carried the transitions of site A's drones (half of all: every drone sends
    # alike) to the learner, and a new version of the weights back — once: router B forwards
    # one copy to router A, which hands it to both drones — more than when the swarm only flew
    link, comm = report["sites"]["link"], report["communication"]["by_kind"]
    assert link["shaped_by"] in ("netem", "relay") and link["delay_ms"] == 20.0
    assert link["a_to_b"] > comm["transitions"]["app_bytes"] / 2
    assert link["b_to_a"] > comm["weights"]["app_bytes"] / comm["weights"]["messages"]
    flew = fly["sites"]["link"]
    assert link["a_to_b"] > flew["a_to_b"] and link["b_to_a"] > flew["b_to_a"]
    # per episode too, where the weights go: B → A carries ~3x a flying episode's (measured)
    assert link["b_to_a"] / report["episodes_flown"] > flew["b_to_a"] / fly["seeds"]
    # AND nothing is left behind
    assert not _left_behind(report)
    assert not processes_mentioning(str(tmp_path / "sites"))


def test_a_failed_start_leaves_no_namespace_or_process():
    # GIVEN drones whose scenario is refused at start (they exit at once)
    before = _namespaces()
    spec = SitesSpec(sites=([0], [1]), seeds=[0], ready_timeout_s=5.0,
                     agent_args=["--method", "epos", "--set", "no_such_field=1"], world_args=["--set", "drones=2"])
    # WHEN the swarm is flown THEN it fails naming the drones that exited, and cleans up
    with pytest.raises(SwarmError, match="drone-0"):
        asyncio.run(fly_two_sites(spec))
    assert _namespaces() == before


def test_training_on_two_sites_refuses_a_split_that_is_not_the_swarms_drones():
    # nothing starts: the split is checked first
    spec = TrainSpec(swarm=SwarmSpec(dataset=None, agents=[0, 1, 2], epos=EposConfig()), episodes=1, seed=0, envs=1)
    with pytest.raises(ValueError, match=r"must split the swarm's drones \[0, 1, 2\]"):
        asyncio.run(train_two_sites(spec, sites=([0], [1, 3])))
