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
policy.npz written).

Faults (`--faults PLAN`, swarm/fly_faults.py; `episode` is the number of the episode the swarm
flies, 0-based, re-flown ones included). The learner is a target ("learner"): killed (its
duration_s restarts it), restarted, frozen, and with `--netns` — the learner then has its own
namespace and veth link, like a drone — partitioned, healed, delayed, made lossy. A restarted
learner (`dorl learner --resume-if-present`, a new incarnation) resumes from its checkpoint,
written after every update before the update's weights went out, so it goes on at the newest
version the drones hold and re-publishes it (they ignore the same version).
    async  the drones never wait: they fly on with the weights they hold, and what they send
           while the learner is away is lost (no subscriber); the restarted learner masks the
           missing first steps of the episode in flight and learns on.
    sync   the batch in flight is re-collected: once the new incarnation reports, the
           orchestrator flies the episodes from its episode count on again, with the same seeds
           (episode_seed(S, e)) under new episode numbers (a drone and the world take each episode
           number once). The drones' streams are keyed by the seed and they hold the same version,
           so the re-flown episodes are the lost ones, transition for transition, and the run still
           learns exactly what `dorl train` learns. The new incarnation starts when no episode is in
           flight, and the next episode starts once it reports. Every wait for a version is bounded
           (`version_timeout_s`), and a new incarnation ends it.
Drones and the world fail as in `swarm fly`. A drone killed (or frozen, or cut off) mid-episode:
the survivors fly the period and the next ones without it; the learner does not wait for its
steps — the world's episode report says which periods it never flew, and a step it flew but whose
transition never came is waited for `world_grace_s` (5 s) after that report — and masks them,
counted per drone (the report's `masks`, `episodes_missing` names who and why). Both modes learn
from such an episode with its mask: re-flying it would not bring the dead drone back. In sync
mode the orchestrator waits only for the drones that can still fly to install each version. The
world restarted: it resumes its episode from its state file and the drones ask again (bounded),
so nothing is lost. A lossy link to the learner (TCP under Zenoh: loss turns into retransmission
delay, and into lost transitions only when a session's lease runs out): what was lost is counted
exactly on the learner's reports, settled on one made after the last update (`transitions.settled`);
in sync mode each batch's wait for its version is bounded and reported (`sync_waits`: how long,
which episodes closed short and why), and a learner whose update's put may have been lost puts
its newest weights again after 5 quiet seconds (`masks.weights_republished`).
The report counts, per episode, the transitions the drones sent and those the learner said it
received (its `received` counts, summed over its incarnations): the difference was lost — on a
cut link, with no learner to take it, or in a killed learner's buffer. It names the faults (when
each landed, what it did), the learner's restarts (how long each took, the version and episode it
resumed at) and the episodes re-flown. The report: episodes flown, updates, wall seconds, episodes per second,
communication by kind (epos, observation, world, transitions, weights: messages and application
bytes the drones counted; the wire bytes the kernel counted on the links to the router), and
the learner's counts (transitions refused by reason, stale dropped, steps masked).
"""

from __future__ import annotations

import asyncio
import os
import secrets
import signal
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from dorl_runtime.agent import roles
from dorl_runtime.agent.envelope import EnvelopeRejected, Kind, open_envelope, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning_protocol import LEARNER_SENDER
from dorl_runtime.agent.world_protocol import WorldCommand
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.env.vecenv import episode_seed
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.children import Child, dorl_command
from dorl_runtime.swarm.faults import LEARNER
from dorl_runtime.swarm.fly import EpisodeAccount, FlySpec, _communication, _episode, _why_out
from dorl_runtime.swarm.fly_faults import FlyFaultInjector, WorldProcess, check_fly_plan
from dorl_runtime.swarm.netns import netem_available
from dorl_runtime.swarm.observer import SwarmObserver
from dorl_runtime.swarm.processes import RELAY_PORT, SwarmProcesses
from dorl_runtime.swarm.relay import DelayRelay
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

log = get_logger("dorl.swarm")
TRAIN_MODES = ("sync", "async")
SETTLE_S = 10.0  # after the last update: bound on the learner's received counts coming in (a lossy link)
SETTLED_AFTER_S = 1.5  # a learner report made this long after the last update counts all that reached it


@dataclass
class TrainSpec:
    swarm: SwarmSpec  # dataset None; agent_args make the agents learning drones (--method do-rl --train ...)
    episodes: int  # the run's length E (the learner's learner.episodes)
    seed: int  # S: episode k flies seed episode_seed(S, k), as `dorl train`'s
    envs: int  # episodes per update (learner.envs): a sync batch
    mode: str = "async"
    world_args: list[str] = field(default_factory=list)  # --config/--set for `dorl world` (the train split)
    learner_args: list[str] = field(default_factory=list)  # --config/--out/... for `dorl learner`
    resume: bool = False  # the first learner resumes the run in its --out (restarted ones: if present)
    episode_timeout_s: float = 600.0
    version_timeout_s: float = 600.0  # bound on an update (sync) and on the last one

    def __post_init__(self) -> None:
        if self.mode not in TRAIN_MODES:
            raise ValueError(f"mode {self.mode!r}: choose one of {', '.join(TRAIN_MODES)}")
        if self.episodes < 1 or self.envs < 1:
            raise ValueError(f"episodes={self.episodes}, envs={self.envs}: both must be >= 1")


class TrainingProcesses(SwarmProcesses):
    """A flying swarm's processes plus the learner service. On loopback the learner runs beside
    the router and the world; on namespaces it has its own namespace and veth link, like a drone
    (the topology's link `learner_link_id`, one above the highest drone id), so a fault plan can
    cut, slow or thin its link alone — through a delay relay where the kernel has no netem."""

    @property
    def learner_link_id(self) -> int:
        return max(self.spec.agents) + 1

    async def _start_relays(self) -> None:
        # the router's namespace exists now and the router is not up yet: the learner's link first
        self.topology.add_agent(self.learner_link_id)
        faults = self.spec.faults.faults if self.spec.faults else ()
        delayed = [f for f in faults if f.action == "delay"]
        if not delayed or netem_available():
            return
        victims: set[int] = set()
        for f in delayed:
            for a in f.agents:
                if a == "root":
                    victims |= set(self.spec.agents)
                elif a == LEARNER:
                    victims.add(self.learner_link_id)
                elif isinstance(a, int):
                    victims.add(a)
        for a in sorted(victims):
            link = self.topology.links[a]
            relay = DelayRelay(self.topology.router_ns, (link.router_addr, RELAY_PORT), ("127.0.0.1", self.port))
            await relay.start()
            self.relays[a] = relay

    def spawn_learner(self, args: list[str]) -> Child:
        endpoint, netns = f"tcp/127.0.0.1:{self.port}", None
        if self.topology is not None:
            link = self.topology.links[self.learner_link_id]
            port = RELAY_PORT if self.learner_link_id in self.relays else self.port
            endpoint, netns = f"tcp/{link.router_addr}:{port}", link.netns
        argv = dorl_command("learner", "--swarm", self.spec.swarm, "--connect", endpoint,
                            "--lease-ms", str(self.spec.lease_ms), *args)
        return self.children.spawn("learner", argv, env=self._auth_env(roles.LEARNER), netns=netns)

    def learner(self) -> Child | None:
        return self.children.get("learner")

    def link_label(self, link: int) -> str:
        return "learner" if link == self.learner_link_id else "drones"


def install_waits(published_at: dict[int, float], installed_at: dict[int, dict[int, float]],
                  drones: list[int]) -> list[float]:
    """For each version past 0 that every drone installed: the last install's time less the first
    time the version was heard of (the learner's report or an install that overtook it)."""
    waits = []
    for v, t in sorted(published_at.items()):
        got = installed_at.get(v, {})
        if v > 0 and all(d in got for d in drones):
            waits.append(max(got[d] for d in drones) - min(t, *got.values()))
    return waits


class LearningTracker:
    """Which weights version the learner published last and which one every drone holds, from
    the learner's reports (learn/report) and the drones' (`{"ev": "weights", "version"}`); and,
    per learner incarnation, its last report (its counts) and the transitions it received."""

    def __init__(self, observer: SwarmObserver, keys: Keys) -> None:
        self.keys = keys
        self.learner: dict[str, Any] | None = None  # the last report of the newest incarnation
        self.incarnation = -1  # the newest incarnation that reported
        self.incarnations: dict[int, dict[str, Any]] = {}  # each one's last report
        self.received: dict[tuple[int, int], int] = {}  # (incarnation, episode) → transitions received
        self.learned: set[int] = set()  # the episodes some incarnation's update learned from
        self.done = False
        self.drones: dict[int, int] = {}  # drone → the version it holds
        # when (monotonic, here) each version's publication and each drone's install were heard of:
        # the time from a new version to the last drone acting on it (drones install between
        # episodes and act on it from their next decision)
        self.published_at: dict[int, float] = {}
        self.installed_at: dict[int, dict[int, float]] = {}
        self.rejected = 0  # learner reports that were not
        self.heard_at = -1.0  # when (monotonic, here) the newest incarnation's last report came
        self.masks: dict[int, dict[str, Any]] = {}  # incarnation → its mask counts (learner's counts())
        self.batches: list[dict[str, Any]] = []  # each update's episodes, why each closed, steps masked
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
        # the learner's liveliness: a sync wait on a learner nobody can reach ends early, saying so
        self.gone_since: float | None = None  # the newest incarnation's token went away then (monotonic)

        def on_alive(sample) -> None:
            gone = sample.kind == zenoh.SampleKind.DELETE
            try:
                loop.call_soon_threadsafe(self._on_alive, str(sample.key_expr).rsplit("/", 1)[-1], gone)
            except RuntimeError:
                pass

        self._alive_sub = observer.session.liveliness().declare_subscriber(keys.learn_alive_all, on_alive)
        self._observer = observer
        self._tasks = [asyncio.create_task(self._pump_drones()), asyncio.create_task(self._pump_learner())]

    async def _pump_drones(self) -> None:
        while True:
            body = await self._drone_q.get()
            if not body.get("world") and body.get("ev") == "weights" and type(body.get("version")) is int:
                self.drones[body["agent"]] = max(self.drones.get(body["agent"], -1), body["version"])
                self.installed_at.setdefault(body["version"], {}).setdefault(body["agent"], time.monotonic())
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
            self._note(env.incarnation, body)
            self._poke()

    def _on_alive(self, incarnation: str, gone: bool) -> None:
        if incarnation.isdigit() and int(incarnation) >= self.incarnation:
            self.gone_since = (self.gone_since or time.monotonic()) if gone else None
            self._poke()

    def _note(self, incarnation: int, body: dict[str, Any]) -> None:
        # the newest incarnation's newest version is the learner's state; a dead one's late
        # report still tells what it counted and received
        if incarnation > self.incarnation or (incarnation == self.incarnation
                                              and body["version"] >= self.learner["version"]):
            self.learner, self.incarnation = body, incarnation
        self.incarnations[incarnation] = body
        if incarnation == self.incarnation:
            self.heard_at = time.monotonic()
        self.masks[incarnation] = {k: body.get(k) for k in ("masked_by_drone", "did_not_fly", "closed_by",
                                                            "republished")}
        if body["ev"] == "weights" and body.get("episodes"):
            self.batches.append({"version": body["version"], "episodes": body["episodes"],
                                 "closed_by": body.get("batch_closed_by", []),
                                 "masked": body.get("batch_masked", 0)})
        for pair in body.get("received", []):
            if isinstance(pair, list) and len(pair) == 2 and all(type(x) is int for x in pair):
                key = (incarnation, pair[0])
                self.received[key] = max(self.received.get(key, 0), pair[1])  # cumulative: a lost report is made good
        if body["ev"] == "weights":
            self.learned.update(e for e in body.get("episodes", []) if type(e) is int)
            self.published_at.setdefault(body["version"], time.monotonic())
        self.done = self.done or body["ev"] == "done"

    def weights_latency(self, drones: list[int]) -> dict[str, Any]:
        """Seconds from the orchestrator first hearing of a new version to the last drone's report
        that it installed it, over the versions every drone installed (all reports heard here, on
        one clock; version 0, the start, excluded). The learner's report and the weights travel by
        different routes, so a drone's install report can overtake the learner's: the version is
        then dated by the first install heard."""
        waits = install_waits(self.published_at, self.installed_at, drones)
        return {"versions": len(waits), "mean_s": float(np.mean(waits)) if waits else None,
                "max_s": float(np.max(waits)) if waits else None,
                "counted": "first report of the version (learner's or a drone's) → the last drone's install report, at the orchestrator"}

    def lost_with_learner(self) -> int:
        """Transitions a replaced (killed) incarnation had received, of episodes no incarnation
        learned from: they died in its buffer."""
        return sum(n for (inc, e), n in self.received.items() if inc != self.incarnation and e not in self.learned)

    def received_in(self, episode: int) -> int:
        """Transitions of `episode` that reached a learner, over all its incarnations."""
        return sum(n for (_, e), n in self.received.items() if e == episode)

    def counts(self) -> dict[str, Any]:
        """The learner's counts, summed over its incarnations (each counts from zero)."""
        refused: dict[str, int] = {}
        out = {"refused": refused, "stale": 0, "masked": 0, "episodes_empty": 0}
        for body in self.incarnations.values():
            for reason, n in (body.get("refused") or {}).items():
                refused[reason] = refused.get(reason, 0) + n
            for k in ("stale", "masked", "episodes_empty"):
                out[k] += body.get(k) or 0
        return out

    def mask_counts(self) -> dict[str, Any]:
        """What the learner masked, summed over its incarnations: steps per drone, steps the world
        said were never flown, and why its episodes closed (learner/assembly.py)."""
        by_drone: dict[str, int] = {}
        closed: dict[str, int] = {}
        did_not_fly = 0
        for m in self.masks.values():
            for d, n in (m.get("masked_by_drone") or {}).items():
                by_drone[d] = by_drone.get(d, 0) + n
            for why, n in (m.get("closed_by") or {}).items():
                closed[why] = closed.get(why, 0) + n
            did_not_fly += m.get("did_not_fly") or 0
        return {"masked_by_drone": dict(sorted(by_drone.items(), key=lambda kv: int(kv[0]))),
                "did_not_fly": did_not_fly, "closed_by": closed,
                "weights_republished": sum(m.get("republished") or 0 for m in self.masks.values()),
                "counted": "masked_by_drone: steps the learner masked, per drone (a drone killed, frozen or cut "
                           "off sends nothing); did_not_fly: of them, steps the world's episode report says the "
                           "drone never flew; closed_by: why each episode closed (complete, moved-on, "
                           "world-grace: flown steps still missing a while after the world's report, timeout); "
                           "weights_republished: times the learner put its newest weights again, nothing having "
                           "come in since it published them (a sync swarm waits on them: the put may have been lost)"}

    def _poke(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait(self, ok, what: str, timeout: float, exited, fail: bool = True) -> bool:
        """Until `ok()` holds (True); after `timeout` seconds SwarmError naming `what`, or False
        when not `fail`."""
        deadline = time.monotonic() + timeout
        while not ok():
            left = deadline - time.monotonic()
            if left <= 0:
                if not fail:
                    return False
                raise SwarmError(f"{what} within {timeout:.0f}s: learner at {self.version}, drones at "
                                 f"{dict(sorted(self.drones.items()))}; exited: {exited()[:10]}")
            try:
                async with asyncio.timeout(min(left, 1.0)):
                    await self._changed.wait()
            except TimeoutError:
                pass
        return True

    @property
    def version(self) -> int:
        return self.learner["version"] if self.learner is not None else -1

    def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        self._observer.unlisten(self._drone_q)
        for sub in (self._sub, self._alive_sub):
            try:
                sub.undeclare()
            except Exception:  # the session may be gone already; we are leaving anyway
                pass


class LearnerProcess:
    """The learner service as a process the orchestrator (and a fault plan) can kill and start
    again: every incarnation runs on the same run folder, so a new one resumes from its
    checkpoint. `restarts` says of each restart how long it took and where it resumed."""

    def __init__(self, processes: TrainingProcesses, tracker: LearningTracker, spec: TrainSpec) -> None:
        self.processes, self.tracker, self.spec = processes, tracker, spec
        self.incarnation = 0
        self.defer_restarts = spec.mode == "sync"  # fly_faults: a new sync incarnation joins between episodes
        self.restarts: list[dict[str, Any]] = []
        self._killed_at: float | None = None

    @property
    def link_id(self) -> int:
        return self.processes.learner_link_id

    def child(self) -> Child | None:
        return self.processes.learner()

    def spawn(self, first: bool = True) -> None:
        # an explicit incarnation, so the orchestrator can tell this one's reports from the last's
        self.incarnation = max(time.time_ns() // 1000, self.incarnation + 1)
        again = (["--resume"] if self.spec.resume else []) if first else ["--resume-if-present"]
        self.processes.spawn_learner([*self.spec.learner_args, *again, "--incarnation", str(self.incarnation)])

    async def kill(self) -> None:
        child = self.child()
        if child is None or not child.alive():
            return
        self._killed_at = time.monotonic()
        child.signal(signal.SIGKILL)
        await asyncio.to_thread(child.proc.wait)  # reaping a process with Zenoh's threads takes ms

    async def restart(self) -> None:
        """Kill the learner if it runs, start a new incarnation, and wait until it reports;
        SwarmError if it does not within the swarm's ready timeout."""
        await self.kill()
        down = self._killed_at if self._killed_at is not None else time.monotonic()
        self._killed_at = None
        self.spawn(first=False)
        t0, me, tr = time.monotonic(), self.incarnation, self.tracker
        await tr.wait(lambda: tr.incarnation == me, "the restarted learner did not come up",
                      self.spec.swarm.ready_timeout_s, self.processes.exited)
        self.restarts.append({"incarnation": me, "down_s": round(time.monotonic() - down, 3),
                              "start_s": round(time.monotonic() - t0, 3),
                              "resumed_version": tr.learner["version"], "resumed_episode": tr.learner["episode"]})


def check_train_plan(plan, episodes: int, periods: int | None, source: str = "<plan>") -> None:
    """`check_fly_plan` for a training swarm: episodes of --episodes, and the learner a target."""
    check_fly_plan(plan, episodes, periods, source, learner=True)


@dataclass
class _Run:
    """What the training loop keeps: the episodes flown, their next number, the re-flown."""

    accounts: list[EpisodeAccount] = field(default_factory=list)
    next_number: int = 0
    reflown: int = 0
    sync_waits: list[dict[str, Any]] = field(default_factory=list)  # per sync batch (_sync_wait)
    settled: str = ""  # how the final received counts were settled (swarm_train)


async def swarm_train(spec: TrainSpec, processes: TrainingProcesses | None = None) -> dict[str, Any]:
    """Bring the learning swarm up, train, take everything down; the report. `processes`: where
    the router(s), world, learner and drones run, not started yet — TrainingProcesses' interface
    (default: TrainingProcesses of `spec.swarm` on this machine; swarm/sites.py passes two sites').
    Its `credentials` are the swarm's, and it is closed on the way out."""
    sw = spec.swarm
    plan = sw.faults if sw.faults is not None and sw.faults.faults else None
    if plan is not None:
        check_train_plan(plan, spec.episodes, None)  # before anything starts
    keys = Keys(sw.swarm)
    if processes is None:
        processes = TrainingProcesses(sw, sw.credentials or Credentials("dorl", secrets.token_urlsafe(18)))
    observer = SwarmObserver(keys)
    tracker: LearningTracker | None = None
    world = WorldProcess(processes, observer, spec.world_args,
                         os.path.join(os.path.dirname(processes.socket_path), "world-state.json"), sw.ready_timeout_s)
    fly = FlySpec(swarm=sw, seeds=[], method="do-rl", world_args=spec.world_args,
                  episode_timeout_s=spec.episode_timeout_s)
    run = _Run()
    faults: FlyFaultInjector | None = None
    learner_proc: LearnerProcess | None = None
    t0 = 0.0

    def on_router_up() -> None:
        # The world and the learner start as soon as the router serves: the learner's torch import
        # (≈ 2 s) and the world's run beside the fork server's imports, not after them. The
        # tracker listens before the learner exists, so no report of it can be missed.
        nonlocal tracker, learner_proc, t0
        observer.open(processes.router_socket, processes.credentials_for(roles.ORCHESTRATOR), sw.lease_ms)
        tracker = LearningTracker(observer, keys)
        learner_proc = LearnerProcess(processes, tracker, spec)
        t0 = time.monotonic()
        world.spawn_if_not_forked()
        learner_proc.spawn()

    try:
        await processes.start_router(on_up=on_router_up)
        world.spawn_if_absent()
        faults = FlyFaultInjector(processes, plan, world, learner_proc) if plan is not None else None
        # the learner first: a learning drone fetches its weights as it starts
        await tracker.wait(lambda: tracker.learner is not None, "the learner did not come up", sw.ready_timeout_s,
                           processes.exited)
        processes.spawn_agents()
        await observer.wait_formed(sw.agents, sw.ready_timeout_s, processes.exited)
        await observer.wait_world(sw.ready_timeout_s, processes.exited)
        startup_s = time.monotonic() - t0
        meter = processes.wire_meter()
        await asyncio.to_thread(meter.start)
        first = run.next_number = tracker.learner["episode"]
        t1 = time.monotonic()
        if spec.mode == "sync":
            await _train_sync(spec, observer, processes, tracker, fly, run, faults)
        else:
            await _train_async(spec, observer, processes, tracker, fly, run, faults)
        await tracker.wait(lambda: tracker.done, "the learner did not finish its last update",
                           spec.version_timeout_s, processes.exited)
        train_s = time.monotonic() - t1
        sent = sum(_sent(a) for a in run.accounts)
        run.settled = await _settle(tracker, run, sent, processes)
        wire = await asyncio.to_thread(meter.wire_bytes)
        learner = dict(tracker.learner)
    finally:
        if faults is not None:
            await faults.close()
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
    return _report(spec, run, learner, tracker, wire, startup_s, train_s, first, faults, learner_proc)


async def _settle(tracker: LearningTracker, run: _Run, sent: int, processes: TrainingProcesses) -> str:
    """Wait (bounded) until the learner's received counts are final: every sent transition
    received, or a report made after the last one could have arrived (the learner reports on
    every tick once it is done); what is still short then was lost. Says which."""
    done_at = time.monotonic()

    def all_in() -> bool:  # per episode: a dead drone's transitions must not make good another's lost
        return all(tracker.received_in(a.episode) >= _sent(a) for a in run.accounts)

    if await tracker.wait(lambda: all_in() or tracker.heard_at >= done_at + SETTLED_AFTER_S,
                          "", SETTLE_S, processes.exited, fail=False):
        return "all received" if all_in() else "a learner report after the last update"
    return f"no learner report within {SETTLE_S:.0f} s of the last update: received may be short"


def _sent(acc: EpisodeAccount) -> int:
    """Transitions the drones said they sent in the episode (a killed drone's are not known)."""
    return sum(f.get("comm", {}).get("transitions", [0, 0])[0] for f in acc.flown.values())


async def _fly(observer: SwarmObserver, processes: TrainingProcesses, fly: FlySpec, run: _Run, seed: int,
               faults: FlyFaultInjector | None) -> None:
    """One episode under the next number, flown with `seed`."""
    if faults is not None and run.accounts:
        # a restarted drone must see the others, and they it, before the episode it flies
        reachable = [d for d in processes.alive_agents() if not faults.partitioned(d)]
        await observer.wait_formed(reachable, fly.swarm.ready_timeout_s, processes.exited, fresh=True)
    run.accounts.append(await _episode(observer, processes, fly, run.next_number, seed, faults))
    run.next_number += 1


async def _train_sync(spec: TrainSpec, observer: SwarmObserver, processes: TrainingProcesses,
                      tracker: LearningTracker, fly: FlySpec, run: _Run, faults: FlyFaultInjector | None) -> None:
    """Batches of `envs` episodes, each flown with the newest version by every drone; a batch
    the learner lost with a killed incarnation is flown again (module docstring)."""
    drones, exited = spec.swarm.agents, processes.exited

    def flying() -> list[int]:
        # a drone killed, frozen or held out by a fault installs nothing: waiting for it would hang
        # the run; it is waited for again once it runs (a restarted drone fetches the newest version)
        return [d for d in drones if _why_out(processes, faults, run.next_number, d) is None]

    while True:
        learned, v, inc = tracker.learner["episode"], tracker.version, tracker.incarnation
        if learned >= spec.episodes:
            return
        await tracker.wait(lambda: all(tracker.drones.get(d, -1) >= v for d in flying()),
                           f"the drones did not all install version {v}", spec.version_timeout_s, exited)
        size = min(spec.envs, spec.episodes - learned)
        flown = 0
        while flown < size and tracker.incarnation == inc:
            await _fly(observer, processes, fly, run, episode_seed(spec.seed, learned + flown), faults)
            flown += 1
        t0, batches = time.monotonic(), len(tracker.batches)
        unreachable_s = spec.swarm.ready_timeout_s  # as long as a learner may take to come up

        def learned_or_unreachable() -> bool:
            gone = tracker.gone_since is not None and time.monotonic() - tracker.gone_since > unreachable_s
            if gone:  # a plan that keeps the learner away longer (a long freeze) ends here too
                raise SwarmError(f"the learner was unreachable for {unreachable_s:.0f}s (its liveliness token "
                                 f"gone) while the swarm waited for it to learn from episodes "
                                 f"{learned}..{learned + size - 1}")
            return tracker.incarnation != inc or tracker.learner["episode"] >= learned + size

        try:
            await tracker.wait(learned_or_unreachable,
                               f"the learner did not learn from episodes {learned}..{learned + size - 1}",
                               spec.version_timeout_s, exited)
        except SwarmError as err:  # why: what reached the learner of the batch, and when it last spoke
            batch = run.accounts[-flown:] if flown else []
            got = ", ".join(f"episode {a.episode}: {tracker.received_in(a.episode)} of {_sent(a)} received"
                            for a in batch)
            heard = time.monotonic() - tracker.heard_at
            raise SwarmError(f"{err} ({got}; the learner's last report came {heard:.1f}s ago)") from None
        run.sync_waits.append(_sync_wait(learned, size, time.monotonic() - t0, tracker.batches[batches:]))
        if tracker.incarnation != inc:  # a new incarnation: what it resumed at says what was lost
            run.reflown += max(0, learned + flown - tracker.learner["episode"])


def _sync_wait(learned: int, size: int, waited_s: float, batches: list[dict[str, Any]]) -> dict[str, Any]:
    """How long a sync batch waited for its version after its last episode, and why: the episodes
    the learner closed short of a step (learner/assembly.py's reasons), with their steps masked."""
    short = {str(e): why for b in batches for e, why in zip(b["episodes"], b["closed_by"]) if why != "complete"}
    return {"episodes": [learned, learned + size - 1], "waited_s": round(waited_s, 3),
            "masked": sum(b["masked"] for b in batches), "closed_short": short}


async def _train_async(spec: TrainSpec, observer: SwarmObserver, processes: TrainingProcesses,
                       tracker: LearningTracker, fly: FlySpec, run: _Run, faults: FlyFaultInjector | None) -> None:
    """Episode after episode until the learner has learned from `episodes` of them: episodes whose
    transitions it dropped as stale, or lost, do not count, so the swarm flies more than that."""
    progress, since = tracker.learner["episode"], time.monotonic()
    while not tracker.done:
        await _fly(observer, processes, fly, run, episode_seed(spec.seed, run.next_number), faults)
        if tracker.learner["episode"] > progress:
            progress, since = tracker.learner["episode"], time.monotonic()
        elif tracker.gone_since is not None and time.monotonic() - tracker.gone_since > spec.swarm.ready_timeout_s:
            raise SwarmError(f"the learner was unreachable for {spec.swarm.ready_timeout_s:.0f}s (its liveliness "
                             f"token gone; at episode {progress}, {len(run.accounts)} flown)")
        elif time.monotonic() - since > spec.version_timeout_s:
            raise SwarmError(f"the learner learned from no episode in {spec.version_timeout_s:.0f}s of flying "
                             f"(at episode {progress}, {len(run.accounts)} flown; its counts: {tracker.learner})")


def _transitions(run: _Run, tracker: LearningTracker) -> dict[str, Any]:
    sent = {a.episode: _sent(a) for a in run.accounts}
    got = {e: tracker.received_in(e) for e in sent}
    lost = {e: sent[e] - got[e] for e in sent if sent[e] > got[e]}
    beyond = {e: got[e] - sent[e] for e in sent if got[e] > sent[e]}
    return {"sent": sum(sent.values()), "received": sum(got.values()), "lost": sum(lost.values()),
            "lost_by_episode": {str(e): n for e, n in sorted(lost.items())},
            "lost_with_learner": tracker.lost_with_learner(),
            # a drone killed mid-episode never reports what it sent, but what it sent may have arrived
            "received_unreported": {str(e): n for e, n in sorted(beyond.items())},
            "settled": run.settled,
            "counted": "sent: what the drones reported sending; received: what the learner reported "
                       "receiving (all its incarnations); lost: the difference, per episode (never reached "
                       "a learner); lost_with_learner: received by a killed incarnation, of episodes no "
                       "incarnation learned from (they died in its buffer)"}


def _drone_timing(accounts: list[EpisodeAccount]) -> dict[str, Any]:
    """The drones' seconds by phase (their reports' `timing`, agent/flight.py), per drone and
    episode: the mean over every account, and the slowest drone's, averaged over the episodes."""
    rows = [[f["timing"] for f in a.flown.values() if isinstance(f.get("timing"), dict)] for a in accounts]
    rows = [r for r in rows if r]
    keys = sorted({k for r in rows for t in r for k in t})
    flat = [t for r in rows for t in r]
    return {"mean_s": {k: float(np.mean([t.get(k, 0.0) for t in flat])) for k in keys},
            "slowest_s": {k: float(np.mean([max(t.get(k, 0.0) for t in r) for r in rows])) for k in keys},
            "accounts": len(flat)}


def _report(spec: TrainSpec, run: _Run, learner: dict[str, Any], tracker: LearningTracker, wire,
            startup_s: float, train_s: float, first: int, faults: FlyFaultInjector | None,
            learner_proc: LearnerProcess) -> dict[str, Any]:
    accounts = run.accounts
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
        "episodes_reflown": run.reflown,
        "first_episode": first,
        "updates": learner["updates"],
        "version": learner["version"],
        "wall_s": train_s,
        "episodes_per_s": flown / train_s if train_s > 0 else None,
        "startup_s": startup_s,
        "communication": _communication(accounts, wire),
        "learner": tracker.counts(),
        "transitions": _transitions(run, tracker),
        "learner_restarts": list(learner_proc.restarts),
        "learner_incarnations": len(tracker.incarnations),
        "weights_latency": tracker.weights_latency(list(spec.swarm.agents)),
        "drone_timing": _drone_timing(accounts),
        "missing": sum(len(m) for a in accounts for m in (a.world or {}).get("missing", {}).values()),
        "timeouts": timeouts,
        "faults": [r.to_json() for r in faults.records] if faults is not None else [],
        "masks": tracker.mask_counts(),
        "episodes_missing": _episodes_missing(accounts),
        "sync_waits": run.sync_waits,
    }


def _episodes_missing(accounts: list[EpisodeAccount]) -> list[dict[str, Any]]:
    """The episodes some drone did not fly all of: per period, who and why (the world's list,
    the orchestrator's reasons), and the drones whose account never came."""
    return [{"episode": a.episode, "seed": a.seed,
             "missing": {str(t): {str(d): why for d, why in sorted(m.items())} for t, m in sorted(a.missing.items())
                         if m},
             "unreported": {str(d): why for d, why in sorted(a.unreported.items())}}
            for a in accounts if any(a.missing.values()) or a.unreported]
