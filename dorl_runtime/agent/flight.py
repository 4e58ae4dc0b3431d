"""The flight loop of a drone process: episodes and their periods, driven over the agent runtime.

For each period of an episode the world starts (`EpisodeStart` on world/episode), the loop asks
the drone's brain (`agent/drone.py`) for its direction and plans, runs the period's EPOS selection
as a tree run of the agent runtime, flies the selected plan (the world answers its sensors), runs
the observation round — a second tree run, of one plan per drone and one iteration, whose global
response is the swarm's sum per cell-minute of counts and values — and lands.

Run numbers. Period t of episode e uses runs `run_number(e, t, SELECTION)` and `(e, t,
OBSERVATION)`: increasing, so the runtime's fencing (a message of a later run is held, of an
earlier one refused) keeps the periods apart without any clock. Greedy drones skip the selection
run; the observation round is never skipped.

Every wait is bounded. A selection run that does not end in `run_timeout_s` flies the plan its
core holds (plan 0 before any); an observation round that does not end lands with the drone's
own readings only (its V̂ then drifts from the swarm's, and the report says so); a world that
does not answer is asked again, `sense_retries` times. Each is counted in the episode's report.

Behind the swarm. A drone that was cut off (frozen past its lease, partitioned) and comes back is
out of step: the survivors repaired its period's runs without it and fly on. It finds out when
its run loses its majority (it saw everyone leave), when it holds a message of a run the swarm
could not have reached with it (past the first run of its next period), when a newer episode
starts, or when the world refuses its flight as of a closed period. It then abandons the episode
at once — its runs end, its timers are cancelled, it sends nothing more of it — and reports what
it flew (`abandoned`: why). The survivors do not wait for it meanwhile: their runs are narrowed to
the drones alive at the episode's start, less every departure since (`AgentRuntime.eligible`),
so its token coming back mid-episode puts it into none of their runs by itself.

Taken back at a period. A drone back mid-episode — a restarted process, or one thawed or healed —
rejoins at the next period the whole swarm agrees on, with no coordinator:

- **the vote**: each member adds to its observation-round plan a 1 for every drone of the episode
  it sees alive (liveliness) that is not one of its runs' drones. The round's sum reaches every
  member alike, so every member computes the same set of drones that all of the round's members
  voted for (`DroneBrain.admitted`), and adds them to its runs from the next period;
- **the welcome**: the first two members (by id: two, in case one dies just then) send each
  admitted drone a WELCOME (on `epos/<drone>/welcome/<from>`): the episode, the period it flies
  from, the members, and the swarm's shared state (`SwarmKnowledge`: V̂'s history, the target,
  the last counts; aggregates only);
- **the rejoin**: the welcomed drone abandons whatever it was still flying, asks the world (the
  stand-in for its own memory and GPS) for the episode's start and the station it stands at
  (`Rejoin` → `Whereabouts`, which also tells the world it flies again from that period), takes
  the newest weights when it learns, and flies from that period with the members. Its report
  says where it came back (`rejoined_at`).

The world learns of the rejoin before any of that period's flights: they follow the period's
selection run, which cannot end without the joiner. Greedy drones have no selection run to
order it by, so they take nobody back: a greedy drone back mid-episode flies again from the next
episode start. Nor do the drones of a training swarm (`take_back`): the learner replays each
drone's recurrent policy from its episode's first step, which a drone taken back did not act
from. A round that times out admits nobody; the vote is held again next period.

Communication is counted by kind — `epos` (the selection runs), `observation` (the observation
rounds), `world` (the episode start received, the flights sent and readings received), and for
a learning drone `transitions` (sent) and `weights` (received; agent/learning.py) — as messages
and application bytes this drone sent (and, for `world` and `weights`, received).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.runtime import AgentRuntime
from dorl_runtime.agent.world_protocol import WORLD_SENDER, EpisodeStart, Flight, Readings, Rejoin, Whereabouts

if TYPE_CHECKING:  # the brain brings the scenario's pydantic and the world model; a dataset agent needs neither
    from dorl_runtime.agent.drone import Decision, DroneBrain

SELECTION, OBSERVATION = 0, 1
MAX_PERIODS = 10_000  # what EpisodeStart accepts; keeps run numbers of episodes apart
COMM_KINDS = ("epos", "observation", "world")
LEARN_KINDS = ("transitions", "weights")  # a learning drone's (agent/learning.py); zero otherwise


def run_number(episode: int, t: int, phase: int) -> int:
    return 1 + episode * 2 * MAX_PERIODS + 2 * t + phase


class Behind(Exception):
    """The swarm has moved on without this drone: the episode under way is abandoned."""


WELCOME_SENDERS = 2  # members that welcome a drone taken back (one may die just then)


@dataclass(frozen=True, eq=False)
class Welcome:
    """A member to a drone the swarm takes back: fly episode `episode` from period `t` with
    `members`; `knowledge` is the swarm's shared state (agent/drone.py SwarmKnowledge's body)."""

    episode: int
    t: int
    members: tuple[int, ...]
    knowledge: bytes

    def to_body(self) -> bytes:
        return pack_map({"episode": self.episode, "t": self.t, "members": list(self.members),
                         "knowledge": self.knowledge})

    @classmethod
    def from_body(cls, body: bytes) -> Welcome:
        obj = unpack_map(body, {"episode": int, "t": int, "members": list, "knowledge": bytes})
        members = obj["members"]
        if not members or not all(type(m) is int and 0 <= m < 1 << 30 for m in members) or len(members) > 1 << 16:
            raise EnvelopeRejected("bad-body", "welcome.members")
        if not 0 < obj["t"] < MAX_PERIODS or obj["episode"] < 0:
            raise EnvelopeRejected("bad-body", f"welcome episode {obj['episode']} t {obj['t']}")
        return cls(obj["episode"], obj["t"], tuple(sorted(set(members))), obj["knowledge"])


WORLD_BEHIND = ("period-closed", "other-episode")  # the world's refusals that mean the swarm moved on


@dataclass(frozen=True, slots=True)
class FlightTimeouts:
    run_s: float = 60.0  # one EPOS run (selection or observation)
    sense_s: float = 5.0  # one query to the world
    sense_retries: int = 12  # then the period is flown without readings
    episode_s: float = 600.0  # waiting for the next episode start before checking the stop flag again


@dataclass
class EpisodeLog:
    """What one drone reports of an episode: no battery, position, station or plan of its own."""

    episode: int
    periods: int = 0
    comm: dict[str, list[int]] = field(default_factory=lambda: {k: [0, 0] for k in (*COMM_KINDS, *LEARN_KINDS)})
    world_received: list[int] = field(default_factory=lambda: [0, 0])
    timeouts: dict[str, int] = field(default_factory=dict)
    abandoned: str | None = None  # why the drone gave the episode up (it was behind the swarm)
    rejoined_at: int | None = None  # the period it came back at (taken back mid-episode)
    admitted: dict[int, list[int]] = field(default_factory=dict)  # period → drones taken back from it
    # seconds by phase, summed over the periods (bench_swarm_train.py's breakdown): where a
    # training swarm's time goes cannot be told from the outside, the tree runs' waits hide it
    timing: dict[str, float] = field(default_factory=dict)

    def count(self, kind: str, messages: int, nbytes: int) -> None:
        row = self.comm[kind]
        row[0] += messages
        row[1] += nbytes

    def timeout(self, what: str) -> None:
        self.timeouts[what] = self.timeouts.get(what, 0) + 1

    def took(self, what: str, since: float) -> float:
        """Add the seconds from `since` (perf_counter) to phase `what`; now."""
        now = time.perf_counter()
        self.timing[what] = self.timing.get(what, 0.0) + now - since
        return now

    def as_report(self) -> dict:
        return {"ev": "flown", "episode": self.episode, "periods": self.periods,
                "comm": {k: list(v) for k, v in self.comm.items()}, "world_received": list(self.world_received),
                "timeouts": dict(self.timeouts), "abandoned": self.abandoned, "timing": dict(self.timing),
                "rejoined_at": self.rejoined_at, "admitted": {str(t): d for t, d in self.admitted.items()}}


Sense = Callable[[bytes], Awaitable[bytes | None]]  # one query to the world: payload in, reply out (None: no reply)
OnPeriod = Callable[["Decision", float, bool], None]  # (decision, reward, last period): a transition
OnEpisode = Callable[[EpisodeStart, "EpisodeLog"], None]  # before the brain resets: e.g. new weights


class FlightLoop:
    def __init__(self, brain: DroneBrain, rt: AgentRuntime, sense: Sense,
                 timeouts: FlightTimeouts = FlightTimeouts(), on_period: OnPeriod | None = None,
                 on_episode: OnEpisode | None = None, take_back: bool = True) -> None:
        """`take_back`: vote to take drones back mid-episode (every drone of a swarm alike; a
        learning swarm does not: the learner replays each drone's recurrent policy from its
        episode's first step, which a drone taken back did not act from)."""
        self.brain, self.rt, self._sense, self.timeouts = brain, rt, sense, timeouts
        self.on_period, self.on_episode = on_period, on_episode
        self.take_back = take_back and brain.method != "greedy"
        self.episodes: asyncio.Queue[EpisodeStart | Welcome] = asyncio.Queue(maxsize=4)
        self._welcomed: tuple[int, int] | None = None  # (episode, t) of the last welcome taken
        self._waiting: dict[int, asyncio.Future] = {}
        self._last_episode = -1
        self.log: EpisodeLog | None = None
        self._behind: str | None = None  # why the episode under way is being abandoned
        self._ended: float | None = None  # perf_counter at the end of the last episode flown
        rt.run_reports = False
        rt.on_run_finished = self._finished
        rt.on_out_of_step = self._out_of_step
        rt.on_welcome = self._on_welcome

    # -- inputs (on the loop) ------------------------------------------------------------------

    def on_episode_payload(self, payload: bytes) -> None:
        """A sample on world/episode; refused (counted) unless it is a newer episode from the world."""
        try:
            env = open_envelope(payload, self.rt.keys.swarm)
            if env.kind is not Kind.WORLD or env.sender != WORLD_SENDER:
                raise EnvelopeRejected("bad-sender", f"{env.kind.name} from {env.sender[:20]} on world/episode")
            start = EpisodeStart.from_body(env.body)
            if start.episode <= self._last_episode:
                raise EnvelopeRejected("stale-episode", f"episode {start.episode} after {self._last_episode}")
            if start.periods > MAX_PERIODS:
                raise EnvelopeRejected("bad-body", f"{start.periods} periods > {MAX_PERIODS}")
            if self.brain.id not in start.drones:
                return  # an episode this drone does not fly in
            if self.episodes.full():
                raise EnvelopeRejected("episode-overflow", f"episode {start.episode}")
        except EnvelopeRejected as rej:
            self.rt.reject(rej.reason, rej.detail)
            return
        self._last_episode = start.episode
        self._world_bytes = len(payload)
        self.episodes.put_nowait(start)
        if self.flying:
            self.fall_behind(f"episode {start.episode} started")

    def _on_welcome(self, env: Envelope) -> None:
        """A member says the swarm takes this drone back: queued for the loop (once per period)."""
        w = Welcome.from_body(env.body)
        if w.episode < self._last_episode or (w.episode, w.t) == self._welcomed:
            return  # an older episode's, or the second sender's copy
        if self.brain.id not in w.members:
            raise EnvelopeRejected("bad-body", f"welcome to episode {w.episode} without drone {self.brain.id}")
        if self.flying and self.brain.episode.episode == w.episode and self._behind is None \
                and self.brain.t >= w.t:
            return  # flying with the swarm already
        if self.episodes.full():
            raise EnvelopeRejected("episode-overflow", f"welcome to episode {w.episode}")
        self._welcomed = (w.episode, w.t)
        self.episodes.put_nowait(w)
        if self.flying:
            self.fall_behind(f"taken back at episode {w.episode} period {w.t}")

    @property
    def flying(self) -> bool:
        return self.log is not None and not self.brain.done

    def _out_of_step(self, what: str, run: int) -> None:
        """The runtime's hint that the swarm may have moved on; held messages only prove it past
        the first run of the next period (the others cannot finish the runs before it without us)."""
        if not self.flying:
            return
        if what == "isolated":
            self.fall_behind(f"run {run} lost its majority")
        elif what == "held" and run > self._next_period_run():
            self.fall_behind(f"held a message of run {run}")

    def _next_period_run(self) -> int:
        brain = self.brain
        first = OBSERVATION if brain.method == "greedy" else SELECTION
        return run_number(brain.episode.episode, brain.t + 1, first)

    def fall_behind(self, why: str) -> None:
        """Abandon the episode under way: every wait of it ends now."""
        if self._behind is not None or not self.flying:
            return
        self._behind = why
        for fut in self._waiting.values():
            if not fut.done():
                fut.set_exception(Behind(why))

    def _finished(self, st, eff) -> None:
        fut = self._waiting.pop(st.run, None)
        if fut is not None and not fut.done():
            fut.set_result((eff.plan, st.core.global_response.copy()))

    # -- the loop ------------------------------------------------------------------------------

    async def run(self) -> None:
        while not self.rt.stop_requested:
            try:
                item = await asyncio.wait_for(self.episodes.get(), self.timeouts.episode_s)
            except TimeoutError:
                continue
            if isinstance(item, Welcome):
                if item.episode >= self._last_episode:  # not overtaken by a newer episode start
                    await self.rejoin(item)
                continue
            await self.fly_episode(item)

    async def fly_episode(self, start: EpisodeStart) -> EpisodeLog:
        brain = self.brain
        log = EpisodeLog(start.episode)
        began = time.perf_counter()
        if self._ended is not None:  # idle between episodes: a sync swarm's wait for the new weights
            log.timing["between"] = began - self._ended
        cpu0 = time.process_time()
        if self.on_episode is not None:
            self.on_episode(start, log)
        brain.reset(start)
        self.log, self._behind = log, None
        # this episode's runs: the drones alive now; a departure leaves them until the next start
        self.rt.eligible = {int(m) for m in self.rt.membership.members if m.isdigit()} & set(start.drones)
        log.world_received[0] += 1
        log.world_received[1] += getattr(self, "_world_bytes", 0)
        return await self._fly_periods(start, log, began, cpu0)

    async def rejoin(self, w: Welcome) -> EpisodeLog:
        """Fly episode `w.episode` from period `w.t`, as the swarm that took this drone back says."""
        brain = self.brain
        log = EpisodeLog(w.episode, rejoined_at=w.t)
        began, cpu0 = time.perf_counter(), time.process_time()
        self.log, self._behind = log, None
        where = await self._whereabouts(w, log)
        if where is not None:
            # the brain's module: loaded already in a flying drone (a dataset agent never gets here)
            from dorl_runtime.agent.drone import DroneError, SwarmKnowledge

            try:
                K, N, S = where.start.history.shape
                known = SwarmKnowledge.from_body(w.knowledge, (K, N, S))
                if self.on_episode is not None:
                    self.on_episode(where.start, log)
                brain.rejoin(where.start, known, where.station)
            except (EnvelopeRejected, DroneError) as err:
                self.rt.reject("bad-welcome", str(err))
                where = None
        if where is None:
            log.abandoned = f"could not rejoin episode {w.episode} at period {w.t}"
            self.log = None
            self._ended = log.took("episode", began)
            self.rt.report(log.as_report())
            return log
        self._last_episode = max(self._last_episode, w.episode)
        self.rt.eligible = set(w.members)
        self.rt.report({"ev": "rejoined", "episode": w.episode, "t": w.t})
        return await self._fly_periods(where.start, log, began, cpu0)

    async def _whereabouts(self, w: Welcome, log: EpisodeLog) -> Whereabouts | None:
        """The world's answer to this drone's rejoin (its station, the episode's start); None when
        it refuses or stays silent."""

        def parse(env: Envelope) -> Whereabouts:
            got = Whereabouts.from_body(env.body)
            if (got.episode, got.t) != (w.episode, w.t):
                raise EnvelopeRejected("bad-body", f"whereabouts of episode {got.episode} t {got.t}")
            return got

        try:
            return await self._ask_world(w.episode, w.t, Rejoin(w.episode, w.t).to_body(), log, parse)
        except Behind:
            return None

    async def _fly_periods(self, start: EpisodeStart, log: EpisodeLog, began: float, cpu0: float) -> EpisodeLog:
        brain = self.brain
        try:
            while not brain.done and not self.rt.stop_requested:
                decision, reward = await self._period(start.episode, log)
                log.periods += 1
                if self.on_period is not None:
                    t0 = time.perf_counter()
                    self.on_period(decision, reward, brain.done)
                    log.took("transition", t0)
                self.rt.report({"ev": "period", "episode": start.episode, "t": brain.t - 1})
        except Behind as why:
            log.abandoned = str(why)
            self._end_run()
            brain.abandon()
        log.timing["cpu"] = time.process_time() - cpu0  # the process's, its Zenoh threads included
        self._ended = log.took("episode", began)
        self.rt.report(log.as_report())
        return log

    def _end_run(self) -> None:
        """The run in flight ends here: no timer of it fires, nothing of it is sent again."""
        st = self.rt.state
        if st is not None and not st.finished:
            st.finished = True
            self.rt.cancel_timers(run=st.run)

    async def _period(self, episode: int, log: EpisodeLog) -> tuple[Decision, float]:
        brain, t = self.brain, self.brain.t
        timeout = self.rt.epos_timeout_s
        now = time.perf_counter()
        decision = brain.decide()
        now = log.took("decide", now)
        selected = None
        if decision.action is not None:
            plans = brain.candidates()
            now = log.took("plans", now)
            got = await self._tree_run(run_number(episode, t, SELECTION), brain.epos_config(timeout), plans,
                                       brain.goal(), "epos", log)
            selected = got[0] if got is not None else self._fallback_plan()
            now = log.took("epos", now)
        flight = brain.flight(selected)
        values = await self._readings(flight, log)
        now = log.took("sense", now)
        own = brain.observation_plan(values, self._joiners())
        got = await self._tree_run(run_number(episode, t, OBSERVATION), brain.observation_config(timeout), own,
                                   brain.observation_goal(), "observation", log)
        admitted: set[int] = set()
        if got is not None:
            totals = got[1]
            members = self.rt.state.view.members
            if self.take_back and t + 1 < brain.episode.periods:
                admitted = brain.admitted(totals, members)
        else:
            totals = own.vector(0)
        now = log.took("observation", now)
        reward = brain.land(totals)
        if admitted:
            self._take_back(admitted, members, log)
        log.took("land", now)
        return decision, reward

    def _joiners(self) -> list[int]:
        """The drones of the episode this one sees alive but flies without: its votes. Greedy
        drones take nobody back (see the module's docstring)."""
        brain, rt = self.brain, self.rt
        if not self.take_back or rt.eligible is None:
            return []
        alive = {int(m) for m in rt.membership.members if m.isdigit()}
        return sorted((alive & set(brain.episode.drones)) - rt.eligible - {brain.id})

    def _take_back(self, admitted: set[int], members, log: EpisodeLog) -> None:
        """The swarm takes `admitted` back from the period this drone is about to fly: into its
        runs and, from the first members, a welcome to each."""
        brain, rt = self.brain, self.rt
        rt.eligible |= admitted
        log.admitted[brain.t] = sorted(admitted)
        if brain.id not in sorted(members)[:WELCOME_SENDERS]:
            return
        body = Welcome(brain.episode.episode, brain.t, tuple(sorted(set(members) | admitted)),
                       brain.knowledge().to_body()).to_body()
        run = run_number(brain.episode.episode, brain.t, SELECTION)
        for j in sorted(admitted):
            log.count("observation", 1, rt.put_env(Kind.WELCOME, j, "welcome", run, 0, "", -1, body))

    def _fallback_plan(self) -> int:
        st = self.rt.state
        return max(0, st.core.selected) if st is not None and st.core is not None else 0

    async def _tree_run(self, run: int, config, plans, goal, kind: str, log: EpisodeLog):
        """One tree run of the runtime; (selected plan, global response), or None on timeout."""
        if self._behind is not None:
            raise Behind(self._behind)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[run] = fut
        try:
            self.rt.start_run(run, config, plans=plans, goal=goal, all_sparse=plans.sparse)
        except EnvelopeRejected as rej:  # a run this drone cannot start (already past it)
            self._waiting.pop(run, None)
            self.rt.reject(rej.reason, rej.detail)
            log.timeout(f"{kind}-not-started")
            return None
        try:
            return await asyncio.wait_for(fut, self.timeouts.run_s)
        except TimeoutError:
            log.timeout(kind)
            st = self.rt.state
            if st is not None and st.run == run:
                st.finished = True
                self.rt.cancel_timers(run=run)
                if st.isolated:  # it lost its link: the swarm went on without it
                    raise Behind(f"run {run} timed out cut off") from None
            return None
        finally:
            self._waiting.pop(run, None)
            meter = self.rt.meter
            log.count(kind, meter.messages_sent, meter.bytes_sent)

    async def _readings(self, flight: Flight, log: EpisodeLog) -> np.ndarray:
        """What the drone's sensors read over its flight (the world's answer); zeros if the world
        stays silent through every retry (counted: the period's V̂ update then misses them)."""

        def parse(env: Envelope) -> np.ndarray:
            got = Readings.from_body(env.body)
            if (got.episode, got.t) != (flight.episode, flight.t) or got.values.shape != flight.ones.shape:
                raise EnvelopeRejected("bad-readings", f"episode {got.episode} t {got.t}, {got.values.size} values")
            return got.values

        values = await self._ask_world(flight.episode, flight.t, flight.to_body(), log, parse)
        return values if values is not None else np.zeros(flight.ones.size)

    async def _ask_world(self, episode: int, t: int, body: bytes, log: EpisodeLog, parse):
        """One query to the world (a flight, a rejoin), asked again while it stays silent or its
        answer is garbled, `sense_retries` times in all; `parse(envelope)` of its answer, or None
        when it refuses (Behind when the refusal says the swarm moved on) or never answers."""
        rt = self.rt
        payload = Envelope(rt.keys.swarm, Kind.WORLD, rt.name, rt.incarnation, episode, 0, "", t, body).encode()
        loop = asyncio.get_running_loop()
        for _ in range(self.timeouts.sense_retries):
            if self._behind is not None:
                raise Behind(self._behind)
            log.count("world", 1, len(payload))
            asked = loop.time()
            reply = await self._sense(payload)
            if reply is None:
                log.timeout("world-silent")
                # with no world serving, a query ends at once: ask again one sense_s after the last
                # ask, so the retries span sense_retries · sense_s (a world restarting comes back)
                await asyncio.sleep(max(0.0, self.timeouts.sense_s - (loop.time() - asked)))
                continue
            log.world_received[0] += 1
            log.world_received[1] += len(reply)
            try:
                env = open_envelope(reply, rt.keys.swarm)
                if env.kind is not Kind.WORLD or env.sender != WORLD_SENDER:
                    raise EnvelopeRejected("bad-sender", f"world answer from {env.sender[:20]}")
                return parse(env)
            except EnvelopeRejected as rej:
                rt.reject(rej.reason, rej.detail)
                log.timeout("world-refused")
                if rej.reason == "world-refused" and rej.detail.startswith(WORLD_BEHIND):
                    raise Behind(f"the world: {rej.detail}") from None
                if rej.reason == "world-refused":
                    return None  # asking again gets the same answer
        return None
