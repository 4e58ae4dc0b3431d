"""`dorl swarm train`: a DO-RL swarm that learns, on this machine — router, world service (the
training split), learner service and N learning drones — and what it measured.

    report = await swarm_train(TrainSpec(swarm=SwarmSpec(None, agents, EposConfig(), agent_args=[...]),
                                         episodes=E, seed=S, envs=8, world_args=[...], learner_args=[...]))

The orchestrator starts the processes as `swarm fly` does (swarm/fly.py: the same processes,
observer and episode accounting) plus `dorl learner`, and starts episode k of the run with seed
`env.vecenv.episode_seed(S, k)`, as `dorl train` draws them. It carries no drone traffic:
transitions go from the drones to the learner, weights from the learner to the drones.

    sync   after each batch of `envs` episodes it waits for the learner's next version and for
           every drone to hold it before it starts the next batch: each episode acts with the
           newest weights, and the run learns exactly what `dorl train` learns.
    async  it starts each episode as soon as the last one is over; drones pick new weights up at
           their next episode's start, and the learner drops transitions older than
           `learner.max_staleness` versions (counted). Episodes left with nothing to learn from
           do not count, so it flies on until the learner has learned from `episodes`; the
           episode in flight then is flown to its end, and the learner refuses its transitions
           ("run-over").

Either way the run ends once the learner reports the last update done (its checkpoint and
policy.npz written). The report: episodes flown, updates, wall seconds, episodes per second,
communication by kind (epos, observation, world, transitions, weights: messages and application
bytes the drones counted; the wire bytes the kernel counted on the links to the router), and
the learner's counts (transitions refused by reason, stale dropped, steps masked).
"""

from __future__ import annotations

import asyncio
import secrets
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from dorl_runtime.agent.envelope import EnvelopeRejected, Kind, open_envelope, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning_protocol import LEARNER_SENDER
from dorl_runtime.agent.world_protocol import WorldCommand
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.env.vecenv import episode_seed
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.children import Child, dorl_command
from dorl_runtime.swarm.fly import EpisodeAccount, FlySpec, _communication, _episode
from dorl_runtime.swarm.observer import SwarmObserver
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

log = get_logger("dorl.swarm")
TRAIN_MODES = ("sync", "async")


@dataclass
class TrainSpec:
    swarm: SwarmSpec  # dataset None; agent_args make the agents learning drones (--method do-rl --train ...)
    episodes: int  # the run's length E (the learner's learner.episodes)
    seed: int  # S: episode k flies seed episode_seed(S, k), as `dorl train`'s
    envs: int  # episodes per update (learner.envs): a sync batch
    mode: str = "async"
    world_args: list[str] = field(default_factory=list)  # --config/--set for `dorl world` (the train split)
    learner_args: list[str] = field(default_factory=list)  # --config/--out/... for `dorl learner`
    episode_timeout_s: float = 600.0
    version_timeout_s: float = 600.0  # bound on an update (sync) and on the last one

    def __post_init__(self) -> None:
        if self.mode not in TRAIN_MODES:
            raise ValueError(f"mode {self.mode!r}: choose one of {', '.join(TRAIN_MODES)}")
        if self.episodes < 1 or self.envs < 1:
            raise ValueError(f"episodes={self.episodes}, envs={self.envs}: both must be >= 1")


class TrainingProcesses(SwarmProcesses):
    """A flying swarm's processes plus the learner service, beside the router and the world."""

    def spawn_learner(self, args: list[str]) -> Child:
        argv = dorl_command("learner", "--swarm", self.spec.swarm, "--connect", f"tcp/127.0.0.1:{self.port}",
                            "--lease-ms", str(self.spec.lease_ms), *args)
        return self.children.spawn("learner", argv, env=self._auth_env(),
                                   netns=self.topology.router_ns if self.topology else None)


class LearningTracker:
    """Which weights version the learner published last and which one every drone holds, from
    the learner's reports (learn/report) and the drones' (`{"ev": "weights", "version"}`)."""

    def __init__(self, observer: SwarmObserver, keys: Keys) -> None:
        self.keys = keys
        self.learner: dict[str, Any] | None = None  # its last report
        self.done = False
        self.drones: dict[int, int] = {}  # drone → the version it holds
        self.rejected = 0  # learner reports that were not
        self._changed = asyncio.Event()
        self._drone_q = observer.listen()
        self._learn_q: asyncio.Queue = asyncio.Queue()
        loop = asyncio.get_running_loop()

        def on_report(sample) -> None:
            try:
                loop.call_soon_threadsafe(self._learn_q.put_nowait, bytes(sample.payload.to_bytes()))
            except RuntimeError:
                pass

        self._sub = observer.session.declare_subscriber(keys.learn_report, on_report)
        self._observer = observer
        self._tasks = [asyncio.create_task(self._pump_drones()), asyncio.create_task(self._pump_learner())]

    async def _pump_drones(self) -> None:
        while True:
            body = await self._drone_q.get()
            if not body.get("world") and body.get("ev") == "weights" and type(body.get("version")) is int:
                self.drones[body["agent"]] = max(self.drones.get(body["agent"], -1), body["version"])
                self._poke()

    async def _pump_learner(self) -> None:
        while True:
            payload = await self._learn_q.get()
            try:
                env = open_envelope(payload, self.keys.swarm)
                if env.kind is not Kind.REPORT or env.sender != LEARNER_SENDER:
                    raise EnvelopeRejected("bad-sender", f"{env.kind.name} from {env.sender[:20]}")
                body = unpack_map(env.body, {"ev": str, "version": int, "episode": int})
            except EnvelopeRejected as rej:
                self.rejected += 1
                log.warning("learner report rejected", reason=rej.reason)
                continue
            if self.learner is None or body["version"] >= self.learner["version"]:
                self.learner = body
            self.done = self.done or body["ev"] == "done"
            self._poke()

    def _poke(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait(self, ok, what: str, timeout: float, exited) -> None:
        """Until `ok()` holds; SwarmError naming `what` after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while not ok():
            left = deadline - time.monotonic()
            if left <= 0:
                raise SwarmError(f"{what} within {timeout:.0f}s: learner at {self.version}, drones at "
                                 f"{dict(sorted(self.drones.items()))}; exited: {exited()[:10]}")
            try:
                async with asyncio.timeout(min(left, 1.0)):
                    await self._changed.wait()
            except TimeoutError:
                pass

    @property
    def version(self) -> int:
        return self.learner["version"] if self.learner is not None else -1

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        self._observer.unlisten(self._drone_q)
        try:
            self._sub.undeclare()
        except Exception:  # the session may be gone already; we are leaving anyway
            pass


async def swarm_train(spec: TrainSpec) -> dict[str, Any]:
    """Bring the learning swarm up, train, take everything down; the report."""
    sw = spec.swarm
    keys = Keys(sw.swarm)
    creds = sw.credentials or Credentials("dorl", secrets.token_urlsafe(18))
    processes = TrainingProcesses(sw, creds)
    observer = SwarmObserver(keys)
    tracker: LearningTracker | None = None
    fly = FlySpec(swarm=sw, seeds=[], method="do-rl", world_args=spec.world_args,
                  episode_timeout_s=spec.episode_timeout_s)
    accounts: list[EpisodeAccount] = []
    try:
        await processes.start_router()
        observer.open(processes.router_socket, creds, sw.lease_ms)
        tracker = LearningTracker(observer, keys)
        t0 = time.monotonic()
        processes.spawn_world(spec.world_args)
        processes.spawn_learner(spec.learner_args)
        # the learner first: a learning drone fetches its weights as it starts
        await tracker.wait(lambda: tracker.learner is not None, "the learner did not come up", sw.ready_timeout_s,
                           processes.exited)
        processes.spawn_agents()
        await observer.wait_formed(sw.agents, sw.ready_timeout_s, processes.exited)
        await observer.wait_world(sw.ready_timeout_s, processes.exited)
        startup_s = time.monotonic() - t0
        meter = processes.wire_meter()
        await asyncio.to_thread(meter.start)
        first = tracker.learner["episode"]
        t1 = time.monotonic()
        await _train(spec, observer, processes, tracker, fly, first, accounts)
        train_s = time.monotonic() - t1
        wire = await asyncio.to_thread(meter.wire_bytes)
        learner = dict(tracker.learner)
    finally:
        if observer.session is not None:
            try:
                observer.world_ctl(WorldCommand("stop"))
            except (zenoh.ZError, RuntimeError):  # the session may be gone already; the processes are stopped next
                pass
        if tracker is not None:
            tracker.close()
        processes.stop_children()
        await observer.close()
        await processes.close()
    return _report(spec, accounts, learner, wire, startup_s, train_s, first)


async def _train(spec: TrainSpec, observer: SwarmObserver, processes: TrainingProcesses, tracker: LearningTracker,
                 fly: FlySpec, first: int, accounts: list[EpisodeAccount]) -> None:
    if spec.mode == "sync":
        await _train_sync(spec, observer, processes, tracker, fly, first, accounts)
    else:
        await _train_async(spec, observer, processes, tracker, fly, first, accounts)
    await tracker.wait(lambda: tracker.done, "the learner did not finish its last update", spec.version_timeout_s,
                       processes.exited)


async def _train_sync(spec: TrainSpec, observer: SwarmObserver, processes: TrainingProcesses,
                      tracker: LearningTracker, fly: FlySpec, first: int, accounts: list[EpisodeAccount]) -> None:
    """Batches of `envs` episodes, each flown with the newest version by every drone."""
    drones, exited = spec.swarm.agents, processes.exited
    k = first
    while k < spec.episodes:
        v = tracker.version
        await tracker.wait(lambda: all(tracker.drones.get(d, -1) >= v for d in drones),
                           f"the drones did not all install version {v}", spec.version_timeout_s, exited)
        for _ in range(min(spec.envs, spec.episodes - k)):
            accounts.append(await _episode(observer, processes, fly, k, episode_seed(spec.seed, k)))
            k += 1
        if k < spec.episodes:
            await tracker.wait(lambda: tracker.version > v and tracker.learner["episode"] >= k,
                               f"the learner did not publish a version after episode {k}", spec.version_timeout_s,
                               exited)


async def _train_async(spec: TrainSpec, observer: SwarmObserver, processes: TrainingProcesses,
                       tracker: LearningTracker, fly: FlySpec, first: int, accounts: list[EpisodeAccount]) -> None:
    """Episode after episode until the learner has learned from `episodes` of them: episodes whose
    transitions it dropped as stale do not count, so the swarm flies more than that."""
    k = first
    progress, since = tracker.learner["episode"], time.monotonic()
    while not tracker.done:
        accounts.append(await _episode(observer, processes, fly, k, episode_seed(spec.seed, k)))
        k += 1
        if tracker.learner["episode"] > progress:
            progress, since = tracker.learner["episode"], time.monotonic()
        elif time.monotonic() - since > spec.version_timeout_s:
            raise SwarmError(f"the learner learned from no episode in {spec.version_timeout_s:.0f}s of flying "
                             f"(at episode {progress}, {k} flown; its counts: {tracker.learner})")


def _report(spec: TrainSpec, accounts: list[EpisodeAccount], learner: dict[str, Any], wire, startup_s: float,
            train_s: float, first: int) -> dict[str, Any]:
    timeouts: dict[str, int] = {}
    for acc in accounts:
        for flown in acc.flown.values():
            for what, n in flown.get("timeouts", {}).items():
                timeouts[what] = timeouts.get(what, 0) + n
    flown = len(accounts)
    return {
        "mode": spec.mode,
        "drones": len(spec.swarm.agents),
        "episodes": learner["episode"],
        "episodes_flown": flown,
        "first_episode": first,
        "updates": learner["updates"],
        "version": learner["version"],
        "wall_s": train_s,
        "episodes_per_s": flown / train_s if train_s > 0 else None,
        "startup_s": startup_s,
        "communication": _communication(accounts, wire),
        "learner": {k: learner.get(k) for k in ("refused", "stale", "masked", "episodes_empty")},
        "missing": sum(len(m) for a in accounts for m in (a.world or {}).get("missing", {}).values()),
        "timeouts": timeouts,
    }
