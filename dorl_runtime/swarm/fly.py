"""`dorl swarm fly`: a DO-RL swarm on this machine — router, world service, N drone processes —
flying one episode per seed, and what it measured.

    report = await swarm_fly(FlySpec(swarm=SwarmSpec(None, agents, EposConfig(), agent_args=[...]),
                                     seeds=[0, 1], world_args=[...]))

The orchestrator starts the processes, waits until every drone sees all the others and the world
serves, then, per seed, tells the world to start an episode and waits (bounded) for the world's
ground truth and every drone's account of it. It carries no drone traffic. The report has the
shape of `dorl evaluate --json` — `{method, seeds, metrics: {name: {mean, std}}}`, the metrics
being the world's, computed exactly as the in-process World does — plus `communication` (by
kind: messages and application bytes the drones counted; the wire bytes the kernel counted on
the links to the router), `episodes` (each seed's start, metrics and missing drones) and `faults`.
"""

from __future__ import annotations

import asyncio
import secrets
import time
from dataclasses import dataclass, field
from typing import Any

from dorl_runtime.agent.flight import COMM_KINDS
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.world_protocol import WorldCommand
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.env.episodes import summarise_means
from dorl_runtime.swarm.observer import SwarmObserver, next_within
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

LEARNER_KINDS = ("transitions", "weights")  # counted by `swarm train`; a flying swarm sends none


@dataclass
class FlySpec:
    swarm: SwarmSpec  # dataset None; agent_args make the agents drones (--method, --config/--set, --policy)
    seeds: list[int]
    method: str = "do-rl"
    world_args: list[str] = field(default_factory=list)  # --config/--set/--testbed for `dorl world`
    episode_timeout_s: float = 600.0


@dataclass
class EpisodeAccount:
    """One episode as the world and the drones reported it."""

    episode: int
    seed: int
    world: dict[str, Any] | None = None
    flown: dict[int, dict[str, Any]] = field(default_factory=dict)

    def complete(self, drones: list[int]) -> bool:
        return self.world is not None and all(d in self.flown for d in drones)


async def swarm_fly(spec: FlySpec) -> dict[str, Any]:
    """Bring the swarm up, fly every seed, take everything down; the report."""
    sw = spec.swarm
    keys = Keys(sw.swarm)
    creds = sw.credentials or Credentials("dorl", secrets.token_urlsafe(18))
    processes = SwarmProcesses(sw, creds)
    observer = SwarmObserver(keys)
    try:
        await processes.start_router()
        observer.open(processes.router_socket, creds, sw.lease_ms)
        processes.spawn_world(spec.world_args)
        processes.spawn_agents()
        t0 = time.monotonic()
        await observer.wait_formed(sw.agents, sw.ready_timeout_s, processes.exited)
        await observer.wait_world(sw.ready_timeout_s, processes.exited)
        startup_s = time.monotonic() - t0
        meter = processes.wire_meter()
        await asyncio.to_thread(meter.start)
        accounts = [await _episode(observer, processes, spec, k, seed) for k, seed in enumerate(spec.seeds)]
        wire = await asyncio.to_thread(meter.wire_bytes)
    finally:
        if observer.session is not None:
            for send in (lambda: observer.ctl({"cmd": "stop"}), lambda: observer.world_ctl(WorldCommand("stop"))):
                try:
                    send()
                except Exception:  # the session may be gone already; the processes are stopped next anyway
                    pass
        processes.stop_children()
        await observer.close()
        await processes.close()
    return _report(spec, accounts, wire, startup_s)


async def _episode(observer: SwarmObserver, processes: SwarmProcesses, spec: FlySpec, episode: int,
                   seed: int) -> EpisodeAccount:
    acc = EpisodeAccount(episode, seed)
    drones = spec.swarm.agents
    q = observer.listen()
    try:
        observer.world_ctl(WorldCommand("episode", episode, seed))
        deadline = time.monotonic() + spec.episode_timeout_s
        while not acc.complete(drones):
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [d for d in drones if d not in acc.flown]
                raise SwarmError(f"episode {episode} (seed {seed}) did not end within {spec.episode_timeout_s:.0f}s: "
                                 f"world report {'in' if acc.world else 'missing'}, drones {missing[:10]} silent; "
                                 f"exited: {processes.exited()[:10]}")
            body = await next_within(q, min(left, 1.0))
            if body is None or body.get("episode") != episode:
                continue
            if body.get("world") and body["ev"] == "episode":
                acc.world = body
            elif not body.get("world") and body["ev"] == "flown" and isinstance(body.get("agent"), int):
                acc.flown[body["agent"]] = body
    finally:
        observer.unlisten(q)
    return acc


def _communication(accounts: list[EpisodeAccount], wire: dict[str, Any] | None) -> dict[str, Any]:
    by_kind = {k: {"messages": 0, "app_bytes": 0} for k in (*COMM_KINDS, *LEARNER_KINDS)}
    for acc in accounts:
        for flown in acc.flown.values():
            for kind, (messages, nbytes) in flown.get("comm", {}).items():
                if kind in by_kind:
                    by_kind[kind]["messages"] += messages
                    by_kind[kind]["app_bytes"] += nbytes
            got = flown.get("world_received", [0, 0])
            by_kind["world"]["messages"] += got[0]
            by_kind["world"]["app_bytes"] += got[1]
    episodes = max(1, len(accounts))
    out: dict[str, Any] = {
        "counted": "messages and application payload bytes (envelope included) the drones sent over "
                   "the tree (epos, observation) and exchanged with the world (world: both ways)",
        "by_kind": by_kind,
        "per_episode": {k: {m: v / episodes for m, v in row.items()} for k, row in by_kind.items()},
    }
    if wire is not None:
        out["wire_bytes"] = wire
    return out


def _report(spec: FlySpec, accounts: list[EpisodeAccount], wire, startup_s: float) -> dict[str, Any]:
    per_seed = [acc.world["metrics"] for acc in accounts]
    timeouts: dict[str, int] = {}
    for acc in accounts:
        for flown in acc.flown.values():
            for what, n in flown.get("timeouts", {}).items():
                timeouts[what] = timeouts.get(what, 0) + n
    return {
        "method": spec.method,
        "seeds": len(accounts),
        "metrics": summarise_means(per_seed),
        "communication": _communication(accounts, wire),
        "episodes": [{"episode": a.episode, "seed": a.seed, "start": a.world.get("start"),
                      "metrics": a.world["metrics"], "missing": a.world.get("missing", {}),
                      "refused": a.world.get("refused", {})} for a in accounts],
        "timeouts": timeouts,
        "faults": [],
        "startup_s": startup_s,
        "drones": len(spec.swarm.agents),
    }
