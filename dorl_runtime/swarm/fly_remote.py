"""`dorl swarm fly --connect ENDPOINT --swarm NAME`: fly episodes on a swarm that runs elsewhere —
containers, Kubernetes pods, other machines — and report them as the local `swarm fly` does.

    report = await fly_remote(RemoteFlySpec("tcp/router:7447", "demo", agents=16, seeds=[0, 1, 2],
                                            credentials=Credentials("dorl", "...")))

Nothing is started here. One observer session joins the swarm's router, waits until drones
0..N-1 each see exactly one another and the world service is alive, then, per seed, commands an
episode and waits (bounded) for the world's ground truth and every drone's account of it
(`swarm/fly.py`'s `_episode`, the same code as a local fly). The swarm keeps running afterwards:
it belongs to whoever deployed it, so no stop command is sent.

Episode numbers. The world refuses an episode number at or below the last one it started
("stale-episode" in its log; it reports nothing), and so do the drones; a long-running world has
seen the episodes of every earlier trigger, and there is no query for its last number. So a
trigger numbers from the wall clock: its first episode is the Unix time in milliseconds
(`first_episode` overrides it), the k-th that plus k — above every earlier trigger's as long as
triggers start more than K milliseconds apart on clocks that agree. It is raised above the last
episode any drone reports having flown (a drone's reports carry its last tree run, which encodes
the episode: `agent/flight.run_number`), which covers a trigger whose clock is behind. A world
that still refuses the number (its clock-less state is newer than every drone's) is caught: the
world's `episode-started` report must arrive within `start_timeout_s`, or the fly stops with that
reason. Numbers stay far below the envelope's 2^63: run numbers are 2·10^4 per episode.

What a remote trigger cannot measure: the wire bytes. They are the kernel's counters on the
hosts' links (`swarm/wirebytes.py`), out of this session's reach; the report says so in
`communication.wire_bytes_note`. Everything else — the world's metrics, the drones' message and
application-byte counts by kind, timeouts, missing drones — is what a local fly reports.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dorl_runtime.agent.flight import MAX_PERIODS
from dorl_runtime.agent.keys import Keys, check_name
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.swarm.fly import EpisodeAccount, FlySpec, _episode, _report
from dorl_runtime.swarm.observer import SwarmObserver, next_within
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

WIRE_NOTE = ("not measured: a remote trigger sees Zenoh samples only; the bytes on the wire are counted by "
             "the kernel on the hosts' links (a local `swarm fly`, or the interface counters of each host)")


@dataclass(frozen=True)
class RemoteFlySpec:
    endpoint: str  # the swarm's router, e.g. tcp/router:7447
    swarm: str  # the drones' and the world's --swarm
    agents: int  # drones 0..agents-1 must be up; the world must fly exactly these
    seeds: list[int]
    credentials: Credentials | None = None
    method: str = "do-rl"  # what the report calls the method: the drones' own command lines decide it
    periods: int | None = None  # the periods the world must fly (None: whatever it flies)
    first_episode: int | None = None  # None: from the wall clock (see the module docstring)
    lease_ms: int = 1000
    ready_timeout_s: float = 300.0
    start_timeout_s: float = 30.0  # the world's `episode-started` after the command
    episode_timeout_s: float = 600.0

    def __post_init__(self) -> None:
        check_name("swarm name", self.swarm)
        if self.agents < 1:
            raise ValueError(f"agents={self.agents}: a swarm flies at least 1 drone")
        if not self.seeds:
            raise ValueError("seeds: give at least one seed")
        if self.first_episode is not None and not 0 <= self.first_episode < 2**62 // (2 * MAX_PERIODS):
            raise ValueError(f"first_episode={self.first_episode}: must be in [0, {2**62 // (2 * MAX_PERIODS)})")
        for name in ("ready_timeout_s", "start_timeout_s", "episode_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value}: must be a positive number of seconds")

    def fly_spec(self) -> FlySpec:
        """The local flyer's spec for the same swarm: what `_episode` and `_report` read."""
        swarm = SwarmSpec(dataset=None, agents=list(range(self.agents)), epos=EposConfig(), swarm=self.swarm,
                          connect=self.endpoint, credentials=self.credentials, lease_ms=self.lease_ms,
                          ready_timeout_s=self.ready_timeout_s, run_timeout_s=self.episode_timeout_s)
        return FlySpec(swarm=swarm, seeds=list(self.seeds), method=self.method,
                       episode_timeout_s=self.episode_timeout_s)


class _Elsewhere:
    """The processes of a remote swarm, as `_episode` asks about them: none of them is ours."""

    @staticmethod
    def exited() -> list[str]:
        return []


def episode_of_run(run: int) -> int:
    """The episode a drone's tree run belongs to (-1 for no run yet): `flight.run_number` inverted."""
    return -1 if run < 1 else (run - 1) // (2 * MAX_PERIODS)


def first_episode(given: int | None, drone_runs: dict[int, tuple[int, int]], now_ms: int) -> int:
    """The first episode number of a trigger: the given one, else the wall clock's milliseconds,
    raised above every episode a drone has reported flying ({drone: (last run, rejected)})."""
    flown = max((episode_of_run(run) for run, _ in drone_runs.values()), default=-1)
    return max(now_ms if given is None else given, flown + 1)


async def fly_remote(spec: RemoteFlySpec, on_formed: Callable[[], None] | None = None) -> dict[str, Any]:
    """Wait for the swarm, fly every seed on it, leave it running; the report. `on_formed` runs
    (on a worker thread) once the swarm is up, right before the first episode: whoever can read
    the links' counters starts them there (`swarm/sites.py`)."""
    fly = spec.fly_spec()
    observer = SwarmObserver(Keys(spec.swarm))
    try:
        observer.open(spec.endpoint, spec.credentials, spec.lease_ms)
        t0 = time.monotonic()
        await observer.wait_formed(fly.swarm.agents, spec.ready_timeout_s, _Elsewhere.exited)
        await observer.wait_world(spec.ready_timeout_s, _Elsewhere.exited)
        startup_s = time.monotonic() - t0
        runs = await observer.ask_runs(fly.swarm.agents, min(5.0, spec.ready_timeout_s))
        first = first_episode(spec.first_episode, runs, time.time_ns() // 1_000_000)
        if on_formed is not None:
            await asyncio.to_thread(on_formed)
        accounts = [await _fly_one(observer, spec, fly, first + k, seed) for k, seed in enumerate(spec.seeds)]
    finally:
        await observer.close()
    report = _report(fly, accounts, None, startup_s)
    report["communication"]["wire_bytes_note"] = WIRE_NOTE
    report["remote"] = {"connect": spec.endpoint, "swarm": spec.swarm, "first_episode": first,
                        "numbered": "given" if spec.first_episode is not None else "wall clock (ms)"}
    return report


async def _fly_one(observer: SwarmObserver, spec: RemoteFlySpec, fly: FlySpec, episode: int,
                   seed: int) -> EpisodeAccount:
    """One episode through `_episode`, with the world's start checked on the side: a refused or
    mismatched episode stops the fly at once instead of after the episode timeout."""
    q = observer.listen()  # before the command goes out: the start report cannot be missed
    flying = asyncio.create_task(_episode(observer, _Elsewhere, fly, episode, seed))
    try:
        await _check_started(q, spec, episode, seed, flying)
        return await flying
    finally:
        observer.unlisten(q)
        if not flying.done():
            flying.cancel()
            try:
                await flying
            except (asyncio.CancelledError, SwarmError):
                pass


async def _check_started(q: asyncio.Queue, spec: RemoteFlySpec, episode: int, seed: int,
                         flying: asyncio.Task) -> None:
    deadline = time.monotonic() + spec.start_timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if flying.done():
            return  # over already (or failed: awaiting it raises)
        body = await next_within(q, min(left, 0.5))
        if body is None or not body.get("world") or body.get("ev") != "episode-started":
            continue
        if body.get("episode") != episode:
            continue
        problem = started_mismatch(body, spec)
        if problem:
            raise SwarmError(f"episode {episode} (seed {seed}): {problem}")
        return
    raise SwarmError(
        f"the world did not start episode {episode} (seed {seed}) within {spec.start_timeout_s:.0f}s: it "
        f"refuses numbers at or below the last one it started (see 'stale-episode' in its log), or its "
        f"reports do not reach {spec.endpoint}; give a higher first episode number")


def started_mismatch(body: dict, spec: RemoteFlySpec) -> str:
    """Why the world's episode start does not fit this trigger ('' when it fits)."""
    drones, periods = body.get("drones"), body.get("periods")
    if drones != spec.agents:
        return (f"the world flies {drones} drones, this trigger waits for {spec.agents} "
                f"(--agents, or the scenario's drones, must be the world's)")
    if spec.periods is not None and periods != spec.periods:
        return f"the world flies {periods} periods, this trigger expects {spec.periods} (--periods / --set periods=)"
    return ""
