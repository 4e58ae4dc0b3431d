"""`dorl swarm fly`: a DO-RL swarm on this machine — router, world service, N drone processes —
flying one episode per seed, and what it measured.

    report = await swarm_fly(FlySpec(swarm=SwarmSpec(None, agents, EposConfig(), agent_args=[...]),
                                     seeds=[0, 1], world_args=[...]))

The orchestrator starts the processes, waits until every drone sees all the others and the world
serves, then, per seed, tells the world to start an episode and waits (bounded) for the world's
ground truth and the account of every drone that can still give one: a drone whose process is
dead or frozen, or that a fault keeps out of the episode, is not waited for (the processes say
who is alive). It carries no drone traffic. The report has the shape of `dorl evaluate --json` —
`{method, seeds, metrics: {name: {mean, std}}}`, the metrics being the world's, computed exactly
as the in-process World does — plus `communication` (by kind: messages and application bytes the
drones counted; the wire bytes the kernel counted on the links to the router), `episodes` (each
seed's start, metrics, and per period the drones that did not fly and why) and `faults` (the
fault plan's, swarm/fly_faults.py: what each did, to whom, when it landed).

The world runs on a state file in the swarm's scratch folder, so a world restarted by a fault
resumes its episode.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import time
from dataclasses import dataclass, field
from typing import Any

from dorl_runtime.agent.flight import COMM_KINDS
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.world_protocol import WorldCommand
from dorl_runtime.agent.roles import ORCHESTRATOR
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.env.episodes import summarise_means
from dorl_runtime.swarm.fly_faults import FlyFaultInjector, WorldProcess, check_fly_plan
from dorl_runtime.swarm.observer import SwarmObserver, next_within
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

LEARNER_KINDS = ("transitions", "weights")  # counted by `swarm train`; a flying swarm sends none


@dataclass
class FlySpec:
    swarm: SwarmSpec  # dataset None; agent_args make the agents drones (--method, --config/--set, --policy);
    # swarm.faults: a flying plan (faults.parse_plan(..., flying=True)), checked against seeds and periods
    seeds: list[int]
    method: str = "do-rl"
    world_args: list[str] = field(default_factory=list)  # --config/--set/--testbed for `dorl world`
    episode_timeout_s: float = 600.0
    periods: int | None = None  # the scenario's periods T, to refuse a fault planned past them


@dataclass
class EpisodeAccount:
    """One episode as the world and the drones reported it."""

    episode: int
    seed: int
    world: dict[str, Any] | None = None
    flown: dict[int, dict[str, Any]] = field(default_factory=dict)
    fliers: list[int] = field(default_factory=list)  # drones able to fly as the episode started
    missing: dict[int, dict[int, str]] = field(default_factory=dict)  # period → drone → why it did not fly
    unreported: dict[int, str] = field(default_factory=dict)  # drones whose account did not come, and why
    rejoined: dict[int, int] = field(default_factory=dict)  # drones taken back mid-episode → the period

    def complete(self, drones: list[int]) -> bool:
        return self.world is not None and all(d in self.flown for d in drones)


async def swarm_fly(spec: FlySpec) -> dict[str, Any]:
    """Bring the swarm up, fly every seed, take everything down; the report."""
    sw = spec.swarm
    plan = sw.faults if sw.faults is not None and sw.faults.faults else None
    if plan is not None:
        check_fly_plan(plan, len(spec.seeds), spec.periods)  # before anything starts
    keys = Keys(sw.swarm)
    creds = sw.credentials or Credentials("dorl", secrets.token_urlsafe(18))
    processes = SwarmProcesses(sw, creds)
    observer = SwarmObserver(keys)
    # the state file lives in the scratch folder, beside the router's socket, and goes with it
    world = WorldProcess(processes, observer, spec.world_args,
                         os.path.join(os.path.dirname(processes.socket_path), "world-state.json"), sw.ready_timeout_s)
    faults = FlyFaultInjector(processes, plan, world, take_back=spec.method != "greedy") if plan is not None else None
    try:
        # The world is the slowest process to come up (its imports, the testbed). With a fork server
        # it is forked first, once the server has loaded what it needs; without one it is spawned as
        # soon as the router serves.
        await processes.start_router(on_up=world.spawn_if_not_forked)
        world.spawn_if_absent()
        observer.open(processes.router_socket, processes.credentials_for(ORCHESTRATOR), sw.lease_ms)
        processes.spawn_agents()
        t0 = time.monotonic()
        await observer.wait_formed(sw.agents, sw.ready_timeout_s, processes.exited)
        await observer.wait_world(sw.ready_timeout_s, processes.exited)
        startup_s = time.monotonic() - t0
        meter = processes.wire_meter()
        await asyncio.to_thread(meter.start)
        accounts = []
        for k, seed in enumerate(spec.seeds):
            if faults is not None and k > 0:
                # a restarted drone must see the others, and they it, before the episode it flies
                reachable = [d for d in processes.alive_agents() if not faults.partitioned(d)]
                await observer.wait_formed(reachable, sw.ready_timeout_s, processes.exited, fresh=True)
            accounts.append(await _episode(observer, processes, spec, k, seed, faults))
        wire = await asyncio.to_thread(meter.wire_bytes)
    finally:
        if faults is not None:
            await faults.close()
        if observer.session is not None:
            for send in (lambda: observer.ctl({"cmd": "stop"}), lambda: observer.world_ctl(WorldCommand("stop"))):
                try:
                    send()
                except Exception:  # the session may be gone already; the processes are stopped next anyway
                    pass
        processes.stop_children()
        await observer.close()
        await processes.close()
    return _report(spec, accounts, wire, startup_s, faults)


def _able(processes, faults: FlyFaultInjector | None, episode: int, agents: list[int]) -> list[int]:
    """The drones that can fly `episode` now: running, not frozen, kept out by no fault."""
    return [d for d in agents if _why_out(processes, faults, episode, d) is None]


def _why_out(processes, faults: FlyFaultInjector | None, episode: int, drone: int) -> str | None:
    """Why a drone cannot fly (now) in `episode`, or None if nothing keeps it from flying.

    `processes` is this machine's `SwarmProcesses`, or a stand-in for a swarm that runs elsewhere
    (swarm/fly_remote.py) with `exited()` only: there nothing is known of the drones' processes."""
    held = faults.held_out(episode, drone) if faults is not None else None
    if held is not None:
        return held
    if not hasattr(processes, "agent"):
        return None
    child = processes.agent(drone)
    if child is None:
        return "not started"
    if not child.alive():
        return f"process exited ({child.proc.poll()})"
    if child.frozen:
        return "frozen"
    return None


async def _episode(observer: SwarmObserver, processes: SwarmProcesses, spec: FlySpec, episode: int,
                   seed: int, faults: FlyFaultInjector | None = None) -> EpisodeAccount:
    acc = EpisodeAccount(episode, seed, fliers=_able(processes, faults, episode, spec.swarm.agents))

    def waiting() -> list[int]:
        """Whose account the episode waits for: those that flew from its start and can still
        report, and those taken back since whose process still runs."""
        back = [d for d in acc.rejoined if hasattr(processes, "agent") and processes.agent(d) is not None
                and processes.agent(d).alive() and not processes.agent(d).frozen]
        return sorted({*(d for d in acc.fliers if _why_out(processes, faults, episode, d) is None), *back})

    q = observer.listen()
    try:
        command = WorldCommand("episode", episode, seed)
        observer.world_ctl(command)
        if faults is not None:
            faults.start_episode(episode, command)
        deadline = time.monotonic() + spec.episode_timeout_s
        while not acc.complete(waiting()):
            left = deadline - time.monotonic()
            if left <= 0:
                silent = [d for d in waiting() if d not in acc.flown]
                raise SwarmError(f"episode {episode} (seed {seed}) did not end within {spec.episode_timeout_s:.0f}s: "
                                 f"world report {'in' if acc.world else 'missing'}, drones {silent[:10]} silent; "
                                 f"exited: {processes.exited()[:10]}")
            # the 1 s wake-up also asks the processes again who is alive
            body = await next_within(q, min(left, 1.0))
            if body is None or body.get("episode") != episode:
                continue
            if body.get("world"):
                if body["ev"] == "episode":
                    acc.world = body
                elif body["ev"] == "period":
                    _note_missing(acc, processes, faults, body)
            elif body["ev"] == "flown" and isinstance(body.get("agent"), int):
                acc.flown[body["agent"]] = body
            elif body["ev"] == "rejoined" and isinstance(body.get("agent"), int) and isinstance(body.get("t"), int):
                acc.rejoined[body["agent"]] = body["t"]
            elif body["ev"] == "period" and faults is not None and isinstance(body.get("t"), int):
                faults.on_period(episode, body["t"])
    finally:
        observer.unlisten(q)
    for t, drones in acc.world.get("missing", {}).items():  # the world's list is the truth; reasons as known
        _note_missing(acc, processes, faults, {"t": int(t), "missing": drones, "reason": None})
    acc.unreported = {d: _why_out(processes, faults, episode, d) or "no account before the episode ended"
                      for d in spec.swarm.agents if d not in acc.flown}
    if faults is not None:
        await faults.end_episode(episode)
    return acc


def _note_missing(acc: EpisodeAccount, processes: SwarmProcesses, faults: FlyFaultInjector | None,
                  period: dict) -> None:
    """Why each drone the world found missing from a period did not fly, as known when it closed."""
    t, why = period.get("t"), acc.missing.setdefault(int(period.get("t", -1)), {})
    for d in period.get("missing", []):
        if d not in why:
            closed = f" ({period['reason']})" if period.get("reason") else ""
            why[d] = _why_out(processes, faults, acc.episode, d) or f"did not fly before period {t} closed{closed}"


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
        if "by_link" in wire:
            out["wire_by_link_counted"] = (
                "bytes on each process's own link to the router, both ways (TCP: Zenoh's framing, keep-alives "
                "and liveliness, not TCP/IP headers; veth: whole frames): the world's link carries world "
                "messages only, the learner's transitions and weights only, the drones' links every kind")
    return out


def _report(spec: FlySpec, accounts: list[EpisodeAccount], wire, startup_s: float,
            faults: FlyFaultInjector | None = None) -> dict[str, Any]:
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
                      "metrics": a.world["metrics"],
                      "missing": {str(t): {str(d): why for d, why in sorted(m.items())}
                                  for t, m in sorted(a.missing.items()) if m},
                      "closed_by": a.world.get("closed_by", []), "refused": a.world.get("refused", {}),
                      "accounts": sorted(a.flown),
                      "rejoined": {str(d): t for d, t in sorted(a.world.get("rejoined", {}).items())},
                      "unreported": {str(d): why for d, why in sorted(a.unreported.items())}} for a in accounts],
        "timeouts": timeouts,
        "faults": [r.to_json() for r in faults.records] if faults is not None else [],
        "startup_s": startup_s,
        "drones": len(spec.swarm.agents),
    }
