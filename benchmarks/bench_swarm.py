"""Swarm figures on this machine: EPOS iteration latency with 16 and 64 agent processes against
a bound from a measured one-hop round trip, the CPU time it took, messages and bytes per
iteration (tree against all-to-all), and memory per agent process. Prints figures; asserts
nothing.

    python3 benchmarks/bench_swarm.py            # 16 and 64 agents
    python3 benchmarks/bench_swarm.py --agents 16 --iterations 40

The one-hop figure is a ping-pong between two agent-like processes over the same router, with
the agents' Zenoh settings and asyncio bridge: half its round trip is what one EPOS message
costs from put to handler. An iteration needs 2 × depth such hops (up the tree, then down).

On a machine with fewer cores than processes the latency follows the CPU time: every hop waits
for a core. So the run's CPU time is printed per iteration (all agent processes, the router),
beside the same runtimes' work over an in-memory bus (envelopes, wire, fencing, the cores; no
Zenoh, no scheduling) and one core's decision alone.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dorl_runtime.agent.commands import CTL_SENDER, RunCommand  # noqa: E402
from dorl_runtime.agent.envelope import Envelope, Kind, pack_map  # noqa: E402
from dorl_runtime.agent.keys import Keys  # noqa: E402
from dorl_runtime.agent.runtime import AgentData, AgentRuntime  # noqa: E402
from dorl_runtime.agent.zconf import Credentials, ZenohOptions, open_session  # noqa: E402
from dorl_runtime.epos.dataset import agent_ids  # noqa: E402
from dorl_runtime.epos.engine import run_cores  # noqa: E402
from dorl_runtime.epos.problem import EposConfig, EposProblem  # noqa: E402
from dorl_runtime.epos.tree import depth_levels  # noqa: E402
from dorl_runtime.logs import configure_logging  # noqa: E402
from dorl_runtime.swarm.children import Children, dorl_command  # noqa: E402
from dorl_runtime.swarm.orchestrator import Swarm  # noqa: E402
from dorl_runtime.swarm.processes import free_port  # noqa: E402
from dorl_runtime.swarm.spec import SwarmSpec  # noqa: E402
from dorl_runtime.swarm.synthetic import write_synthetic_dataset  # noqa: E402


def _echo(endpoint: str, user: str, password: str) -> None:
    """Child process: answer every ping on bench/ping with a pong, through an asyncio loop."""

    async def main():
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue()
        creds = Credentials(user, password) if user else None
        opts = ZenohOptions(mode="client", connect=(endpoint,), credentials=creds)
        with open_session(opts) as s:
            sub = s.declare_subscriber(
                "dorl/bench/ping", lambda smp: loop.call_soon_threadsafe(q.put_nowait, bytes(smp.payload.to_bytes())))
            print("ready", flush=True)
            try:
                while True:
                    p = await q.get()
                    if p == b"stop":
                        break
                    s.put("dorl/bench/pong", p, congestion_control=zenoh.CongestionControl.BLOCK)
            finally:
                sub.undeclare()

    asyncio.run(main())


async def one_hop_s(rounds: int = 300) -> float:
    """Median one-way time agent → router → agent (half a ping-pong between two processes), through
    a router of its own beside the swarm's: the swarm's router enforces roles, under which no
    process may use a key outside the swarm's protocol (benchmarks/bench_acl.py measures what the
    access control adds to a hop: nothing above the noise at 16 agents, 1.29× at 64)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    kids = Children()
    env = {k: v for k, v in os.environ.items() if not k.startswith("DORL_ZENOH_")}
    router = kids.spawn("router", dorl_command("router", "--listen", endpoint), env=env, stdout=subprocess.PIPE)
    try:
        if not router.proc.stdout.readline().startswith(b"dorl-router ready"):
            raise RuntimeError("the benchmark's router did not start")
        echo = kids.spawn("echo", [sys.executable, __file__, "--echo", endpoint, "", ""], env=env,
                          stdout=subprocess.PIPE)
        assert echo.proc.stdout.readline().startswith(b"ready")
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue()
        opts = ZenohOptions(mode="client", connect=(endpoint,))
        with open_session(opts) as s:
            sub = s.declare_subscriber(
                "dorl/bench/pong", lambda smp: loop.call_soon_threadsafe(q.put_nowait, bytes(smp.payload.to_bytes())))
            try:
                rtts = []
                payload = b"x" * 300  # about one EPOS message
                # the echo's subscription reaches the router asynchronously after its "ready": ping
                # until the first pong comes back, then measure
                for _ in range(100):
                    s.put("dorl/bench/ping", payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    try:
                        async with asyncio.timeout(0.1):
                            await q.get()
                        break
                    except TimeoutError:
                        continue
                else:
                    raise RuntimeError("the echo process never answered a ping within 10 s")
                while not q.empty():  # late pongs of the probes
                    q.get_nowait()
                for i in range(rounds + 20):
                    t0 = time.perf_counter()
                    s.put("dorl/bench/ping", payload, congestion_control=zenoh.CongestionControl.BLOCK)
                    async with asyncio.timeout(5):
                        await q.get()
                    if i >= 20:  # warm-up
                        rtts.append(time.perf_counter() - t0)
                s.put("dorl/bench/ping", b"stop")
            finally:
                sub.undeclare()
        return statistics.median(rtts) / 2
    finally:
        kids.stop_all()


def tree_depth(agents: int, children: int = 2) -> int:
    levels, size, width = 0, 0, 1
    while size < agents:
        size += width
        width *= children
        levels += 1
    return levels - 1


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _agents_data(dataset: Path) -> list[AgentData]:
    """Every agent's data as its process reads it (sparse integer plans where they are)."""
    return [AgentData.from_dataset(dataset, a) for a in agent_ids(dataset)]


def compute_step_s(dataset: Path, iterations: int) -> float:
    """Time one agent core spends per iteration (in-process engine, no network, no encoding),
    with the plans and the decision model an agent process has."""
    data = _agents_data(dataset)
    problem = EposProblem(tuple(d.plans for d in data), data[0].goal, tuple(d.agent for d in data))
    cfg = EposConfig(iterations=iterations, seed=1)
    run_cores(problem, cfg, encode=False)
    t0 = time.perf_counter()
    run_cores(problem, cfg, encode=False)
    return (time.perf_counter() - t0) / (iterations * problem.agents)


def runtimes_in_memory(dataset: Path, iterations: int, runs: int = 3) -> tuple[float, float]:
    """CPU seconds per iteration, and per EPOS message, of every agent's `AgentRuntime` (what an
    agent process runs on its loop, less Zenoh) over an in-memory bus: FIFO delivery, no
    timers firing. The best of `runs` runs after a first one; run starts are left out."""
    keys = Keys("bench")
    queue: list[tuple[str, bytes]] = []
    rts = {d.agent: AgentRuntime(d, keys, 1, put=lambda k, p: queue.append((k, p)), set_timer=lambda t, d: None,
                                 cancel_timer=lambda t: None) for d in _agents_data(dataset)}
    for rt in rts.values():
        for a in rts:
            rt.on_liveliness(keys.alive(str(a), 1), False)
    best = (math.inf, math.inf)
    for run in range(runs + 1):
        cmd = RunCommand(run, EposConfig(iterations=iterations, seed=1, timeout=2.0), all_sparse=True).to_map()
        ctl = Envelope(keys.swarm, Kind.CTL, CTL_SENDER, 0, run, 0, "", -1, pack_map(cmd)).encode()
        for rt in rts.values():
            rt.on_payload("ctl", keys.ctl, ctl)
        cpu, messages = 0.0, 0
        while queue:
            key, payload = queue.pop(0)
            parts = key.split("/")
            if parts[2] == "epos":
                t0 = time.process_time()
                rts[int(parts[3])].on_payload("epos", key, payload)
                cpu += time.process_time() - t0
                messages += 1
        if run:
            best = min(best, (cpu / iterations, cpu / max(1, messages)))
    return best


def _cpu_s(pids) -> float:
    """User + system CPU seconds of these processes, all threads."""
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def compute_bound_s(agents: int, step_s: float, hop_s: float, cpus: int, children: int = 2) -> float:
    """Communication bound plus compute: each tree level's cores share the machine's CPUs."""
    levels = depth_levels(agents, children)
    compute = sum(math.ceil(len(lv) / cpus) * step_s for lv in levels)
    return compute + 2 * (len(levels) - 1) * hop_s


async def bench(agents: int, iterations: int, dataset: Path) -> dict:
    cfg = EposConfig(iterations=iterations, seed=1, timeout=2.0)
    out: dict = {"agents": agents, "depth": tree_depth(agents)}
    t0 = time.perf_counter()
    spec = SwarmSpec(str(dataset), list(range(agents)), cfg, ready_timeout_s=600, run_timeout_s=600)
    async with Swarm(spec) as sw:
        out["bring_up_s"] = time.perf_counter() - t0
        hop = await one_hop_s()
        await sw.run()  # the first run warms caches
        agent_pids = [c.pid for c in sw.children.all() if c.name.startswith("agent-") and c.alive()]
        router = sw.children["router"].pid
        cpu0 = _cpu_s(agent_pids), _cpu_s([router])
        tree = await sw.run()
        cpu1 = _cpu_s(agent_pids), _cpu_s([router])
        out["rss_mb"] = [rss_mb(c.pid) for c in sw.children.all() if c.name.startswith("agent-") and c.alive()]
        out["router_rss_mb"] = rss_mb(sw.children["router"].pid)
    spec_a2a = SwarmSpec(str(dataset), list(range(agents)), cfg, mode="all-to-all",
                         ready_timeout_s=600, run_timeout_s=600)
    async with Swarm(spec_a2a) as sw:
        a2a = await sw.run()
    lat = [b - a for a, b in zip(tree.iteration_t, tree.iteration_t[1:])]
    out.update(
        one_hop_ms=hop * 1e3,
        bound_ms=2 * out["depth"] * hop * 1e3,
        iteration_ms_median=statistics.median(lat) * 1e3,
        iteration_ms_p90=sorted(lat)[int(0.9 * (len(lat) - 1))] * 1e3,
        tree_msgs_per_it=tree.messages / iterations,
        tree_app_bytes_per_it=tree.bytes / iterations,
        tree_wire_bytes_per_it=tree.wire_bytes["total"] / iterations,
        a2a_msgs_per_it=a2a.messages / iterations,
        a2a_app_bytes_per_it=a2a.bytes / iterations,
        a2a_wire_bytes_per_it=a2a.wire_bytes["total"] / iterations,
        completed=tree.completed and a2a.completed,
        agents_cpu_ms_per_it=(cpu1[0] - cpu0[0]) / iterations * 1e3,
        router_cpu_ms_per_it=(cpu1[1] - cpu0[1]) / iterations * 1e3,
    )
    mem_it, mem_msg = runtimes_in_memory(dataset, iterations)
    out["memory_bus_ms_per_it"] = mem_it * 1e3
    out["memory_bus_us_per_msg"] = mem_msg * 1e6
    step = compute_step_s(dataset, iterations)
    out["step_ms"] = step * 1e3
    out["compute_bound_ms"] = compute_bound_s(agents, step, hop, os.cpu_count() or 1) * 1e3
    return out


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--echo":
        _echo(*sys.argv[2:5])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, action="append", help="Swarm sizes (default 16 and 64).")
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--plans", type=int, default=64)
    ap.add_argument("--dim", type=int, default=1920, help="Plan length (8×8 cells × 30 minutes).")
    args = ap.parse_args()
    sizes = args.agents or [16, 64]
    configure_logging(False, "warning")
    print(f"swarm benchmark: {os.cpu_count()} CPUs, {args.plans} plans × {args.dim} values per agent, "
          f"{args.iterations} iterations; agent processes over one Zenoh router on loopback")
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            ds = write_synthetic_dataset(Path(tmp) / f"ds{n}", agents=n, plans=args.plans, dim=args.dim, ones=40,
                                         seed=n)
            r = asyncio.run(bench(n, args.iterations, ds))
            rss = r["rss_mb"]
            print(f"\n{n} agents (tree depth {r['depth']}), up in {r['bring_up_s']:.1f} s, completed={r['completed']}")
            print(f"  one hop (agent→router→agent, median) {r['one_hop_ms']:.3f} ms; "
                  f"bound 2×depth×hop = {r['bound_ms']:.2f} ms")
            print(f"  iteration latency: median {r['iteration_ms_median']:.2f} ms, p90 {r['iteration_ms_p90']:.2f} ms "
                  f"= {r['iteration_ms_median'] / r['bound_ms']:.2f}× the bound (target ≤ 3×)")
            print(f"  CPU per iteration: agent processes {r['agents_cpu_ms_per_it']:.1f} ms, router "
                  f"{r['router_cpu_ms_per_it']:.1f} ms (the run's, whole processes; the clock ticks 10 ms); "
                  f"the same runtimes over an in-memory bus {r['memory_bus_ms_per_it']:.1f} ms "
                  f"({r['memory_bus_us_per_msg']:.0f} µs per message)")
            print(f"  one core's compute per iteration {r['step_ms']:.2f} ms; with it, levels sharing "
                  f"{os.cpu_count()} CPUs: bound {r['compute_bound_ms']:.2f} ms = "
                  f"{r['iteration_ms_median'] / r['compute_bound_ms']:.2f}× measured/bound")
            print(f"  per iteration   tree: {r['tree_msgs_per_it']:.0f} messages (2·(U−1) = {2 * (n - 1)}), "
                  f"{r['tree_app_bytes_per_it']:.0f} app bytes, {r['tree_wire_bytes_per_it']:.0f} wire bytes")
            print(f"           all-to-all: {r['a2a_msgs_per_it']:.0f} messages (U·(U−1) = {n * (n - 1)}), "
                  f"{r['a2a_app_bytes_per_it']:.0f} app bytes, {r['a2a_wire_bytes_per_it']:.0f} wire bytes")
            saving_m = 1 - r["tree_msgs_per_it"] / r["a2a_msgs_per_it"]
            saving_b = 1 - r["tree_wire_bytes_per_it"] / r["a2a_wire_bytes_per_it"]
            print(f"  tree saves {100 * saving_m:.1f} % of messages and {100 * saving_b:.1f} % of wire bytes "
                  f"(the paper reports about 94 %)")
            print(f"  memory: agent RSS median {statistics.median(rss):.1f} MB, max {max(rss):.1f} MB "
                  f"(target ≤ 80 MB); router {r['router_rss_mb']:.1f} MB")


if __name__ == "__main__":
    main()
