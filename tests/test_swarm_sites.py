"""Two sites across a slow link: two Zenoh routers on separate network namespaces joined to each
other, drones split between them on namespaces of their own, the world at site A, a delay on
the link between the sites. The swarm flies `dorl evaluate`'s episode exactly, and the report
shows the bytes that crossed between the sites, as the kernel counted them."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess

import pytest

from dorl_runtime.swarm.children import dorl_command
from dorl_runtime.swarm.netns import netns_supported
from dorl_runtime.swarm.sites import SitesSpec, fly_two_sites
from dorl_runtime.swarm.spec import SwarmError

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(os.geteuid() != 0 or not netns_supported(),
                       reason="two sites need network namespaces and veth pairs (root with iproute2)"),
]
SCENARIO = ["--set", "drones=4", "--set", "periods=2", "--set", "testbed=dense"]


def _namespaces() -> set[str]:
    try:
        return set(os.listdir("/var/run/netns"))
    except FileNotFoundError:
        return set()


def _evaluate(method: str) -> dict:
    res = subprocess.run(dorl_command("evaluate", "--method", method, "--drones", "4", "--periods", "2",
                                      "--seeds", "1", "--json"), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


def test_a_swarm_across_two_sites_flies_the_evaluate_episode():
    # GIVEN drones 0 and 2 (the tree's root among them) and the world at site A, drones 1 and 3
    # at site B, 20 ms each way on the link between the sites
    before = _namespaces()
    spec = SitesSpec(sites=([0, 2], [1, 3]), seeds=[0], method="epos", delay_ms=20.0,
                     agent_args=["--method", "epos", *SCENARIO], world_args=[*SCENARIO, "--set", "split=eval"])
    # WHEN the swarm flies one episode, triggered through router A
    report = asyncio.run(fly_two_sites(spec))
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
    assert _namespaces() == before


def test_a_failed_start_leaves_no_namespace_or_process():
    # GIVEN drones whose scenario is refused at start (they exit at once)
    before = _namespaces()
    spec = SitesSpec(sites=([0], [1]), seeds=[0], ready_timeout_s=5.0,
                     agent_args=["--method", "epos", "--set", "no_such_field=1"], world_args=["--set", "drones=2"])
    # WHEN the swarm is flown THEN it fails naming the drones that exited, and cleans up
    with pytest.raises(SwarmError, match="drone-0"):
        asyncio.run(fly_two_sites(spec))
    assert _namespaces() == before
