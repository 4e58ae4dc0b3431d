"""Agents on their own network hosts (Linux network namespaces joined by veth links): traffic
really crosses interfaces, a cut link is a real partition, and bytes are read off the links."""

from __future__ import annotations

import asyncio
import subprocess

import pytest

from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.faults import parse_plan
from dorl_runtime.swarm.netns import Topology, netns_supported
from dorl_runtime.swarm.orchestrator import Swarm
from dorl_runtime.swarm.spec import SwarmSpec
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = [
    pytest.mark.timeout(150),
    pytest.mark.skipif(not netns_supported(), reason="needs root and `ip netns` (network namespaces)"),
]
AGENTS = 5


def _leftover_namespaces(tag: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [l for l in out.splitlines() if l.startswith(f"dr{tag}")]


def test_topology_links_and_cleanup():
    with Topology([0, 7]) as topo:
        tag = topo.tag
        a = topo.links[7]
        # the agent's namespace reaches the router's address over its veth, and only that
        res = subprocess.run(["ip", "netns", "exec", a.netns, "ip", "-br", "addr", "show", "eth0"],
                             capture_output=True, text=True, check=True)
        assert a.agent_addr in res.stdout
        assert set(topo.link_bytes()) == {0, 7}
    assert _leftover_namespaces(tag) == []


def test_partition_and_heal_during_a_run(tmp_path):
    # GIVEN five agents, each on its own namespace, and a plan that cuts agent 1 off for 2 s
    ds = write_synthetic_dataset(tmp_path / "ds", agents=AGENTS, plans=8, dim=64, seed=2)
    plan = parse_plan({"fault": [{"action": "partition", "at_s": 0.3, "agents": [1], "duration_s": 2.0}]},
                      list(range(AGENTS)))
    cfg = EposConfig(iterations=300, seed=4, timeout=1.0)
    spec = SwarmSpec(str(ds), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=60)

    async def go():
        async with Swarm(spec) as sw:
            tag = sw.topology.tag
            return tag, await sw.run(), await sw.run()

    tag, first, second = asyncio.run(go())
    # THEN the four others finish the run without it, after about one lease
    assert first.completed and first.survivors == [0, 2, 3, 4]
    rec = first.faults[0]
    assert rec.detect_s is not None and 0.3 < rec.detect_s < 5
    # AND the healed agent is back for the next run, whose bytes were counted on the veths
    assert second.completed and second.survivors == list(range(AGENTS))
    assert second.wire_bytes["source"] == "veth"
    assert second.wire_bytes["total"] > second.bytes
    assert _leftover_namespaces(tag) == []


def test_delay_and_loss_slow_the_run_but_change_no_selection(tmp_path):
    # GIVEN run 0 clean, then run 1 with the root's link delayed by 25 ms each way and 20 % of
    # a leaf's frames lost (netem where the kernel has it; else a relay and a BPF classifier)
    ds = write_synthetic_dataset(tmp_path / "ds", agents=AGENTS, plans=6, dim=32, seed=8)
    plan = parse_plan({"fault": [
        {"action": "delay", "run": 1, "at_s": 0.0, "agents": ["root"], "delay_ms": 25},
        {"action": "loss", "run": 1, "at_s": 0.0, "agents": [0], "loss_pct": 20},
    ]}, list(range(AGENTS)))
    cfg = EposConfig(iterations=30, seed=6, timeout=2.0)
    spec = SwarmSpec(str(ds), list(range(AGENTS)), cfg, faults=plan, run_timeout_s=90)

    async def go():
        async with Swarm(spec) as sw:
            return await sw.run(), await sw.run()

    clean, faulty = asyncio.run(go())
    assert clean.completed and faulty.completed
    assert all(f.applied_t is not None for f in faulty.faults), [f.skipped for f in faulty.faults]
    methods = {f.fault.action: f.method for f in faulty.faults}
    assert methods["delay"] in ("netem", "relay") and methods["loss"] in ("netem", "bpf-loss")
    # THEN TCP and the bounded waits hide the faults from EPOS: the same selections, only later
    assert faulty.selected == clean.selected
    lat = lambda r: sorted(b - a for a, b in zip(r.iteration_t, r.iteration_t[1:]))[len(r.iteration_t) // 2]
    assert lat(faulty) > lat(clean) + 0.025  # at least one delayed hop more per iteration


def test_a_delayed_agent_is_in_the_next_run(tmp_path):
    # GIVEN eight agents and a delay on one agent's link through run 0 (a relay on kernels
    # without netem, served by the orchestrator's loop), while the fault-free reference is computed
    agents = 8
    ds = write_synthetic_dataset(tmp_path / "ds", agents=agents, plans=16, dim=96, seed=4)
    plan = parse_plan({"fault": [{"action": "delay", "at_iteration": 3, "agents": [3], "delay_ms": 50}]},
                      list(range(agents)))
    cfg = EposConfig(iterations=60, seed=2, timeout=2.0)
    spec = SwarmSpec(str(ds), list(range(agents)), cfg, faults=plan, run_timeout_s=90)

    async def go():
        async with Swarm(spec) as sw:
            return await sw.run(), await sw.run()

    first, second = asyncio.run(go())
    # THEN the delayed agent stays a member: run 0 ends with all eight, and run 1 starts on a
    # fresh, complete view of all eight (nobody dropped out while the loop was busy)
    assert first.completed and first.survivors == list(range(agents))
    assert first.faults[0].applied_t is not None and first.faults[0].in_run
    assert abs(first.faults[0].landed_iteration - 3) <= 1
    assert first.fault_free_global_cost is not None and first.cost_vs_fault_free() is not None
    assert second.completed and second.members == list(range(agents)) and second.missing_at_start == {}
    assert second.survivors == list(range(agents))
