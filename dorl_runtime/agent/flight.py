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
at once — its runs end, its timers are cancelled, it sends nothing more of it — reports what it
flew (`abandoned`: why) and flies again from the next episode start. The survivors do not wait
for it meanwhile: their runs are narrowed to the drones alive at the episode's start, less
every departure since (`AgentRuntime.eligible`), so its token coming back mid-episode puts it
into none of their runs. That needs no liveliness change from the drone (a token withdrawn and
declared again would be a join racing the next episode's start); it joins at the next episode
start, as a restarted drone does.

Communication is counted by kind — `epos` (the selection runs), `observation` (the observation
rounds), `world` (the episode start received, the flights sent and readings received), and for
a learning drone `transitions` (sent) and `weights` (received; agent/learning.py) — as messages
and application bytes this drone sent (and, for `world` and `weights`, received).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope
from dorl_runtime.agent.runtime import AgentRuntime
from dorl_runtime.agent.world_protocol import WORLD_SENDER, EpisodeStart, Flight, Readings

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

    def count(self, kind: str, messages: int, nbytes: int) -> None:
        row = self.comm[kind]
        row[0] += messages
        row[1] += nbytes

    def timeout(self, what: str) -> None:
        self.timeouts[what] = self.timeouts.get(what, 0) + 1

    def as_report(self) -> dict:
        return {"ev": "flown", "episode": self.episode, "periods": self.periods,
                "comm": {k: list(v) for k, v in self.comm.items()}, "world_received": list(self.world_received),
                "timeouts": dict(self.timeouts), "abandoned": self.abandoned}


Sense = Callable[[bytes], Awaitable[bytes | None]]  # one query to the world: payload in, reply out (None: no reply)
OnPeriod = Callable[["Decision", float, bool], None]  # (decision, reward, last period): a transition
OnEpisode = Callable[[EpisodeStart, "EpisodeLog"], None]  # before the brain resets: e.g. new weights


class FlightLoop:
    def __init__(self, brain: DroneBrain, rt: AgentRuntime, sense: Sense,
                 timeouts: FlightTimeouts = FlightTimeouts(), on_period: OnPeriod | None = None,
                 on_episode: OnEpisode | None = None) -> None:
        self.brain, self.rt, self._sense, self.timeouts = brain, rt, sense, timeouts
        self.on_period, self.on_episode = on_period, on_episode
        self.episodes: asyncio.Queue[EpisodeStart] = asyncio.Queue(maxsize=4)
        self._waiting: dict[int, asyncio.Future] = {}
        self._last_episode = -1
        self.log: EpisodeLog | None = None
        self._behind: str | None = None  # why the episode under way is being abandoned
        rt.run_reports = False
        rt.on_run_finished = self._finished
        rt.on_out_of_step = self._out_of_step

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
                start = await asyncio.wait_for(self.episodes.get(), self.timeouts.episode_s)
            except TimeoutError:
                continue
            await self.fly_episode(start)

    async def fly_episode(self, start: EpisodeStart) -> EpisodeLog:
        brain = self.brain
        log = EpisodeLog(start.episode)
        if self.on_episode is not None:
            self.on_episode(start, log)
        brain.reset(start)
        self.log, self._behind = log, None
        # this episode's runs: the drones alive now; a departure leaves them until the next start
        self.rt.eligible = {int(m) for m in self.rt.membership.members if m.isdigit()} & set(start.drones)
        log.world_received[0] += 1
        log.world_received[1] += getattr(self, "_world_bytes", 0)
        try:
            while not brain.done and not self.rt.stop_requested:
                decision, reward = await self._period(start.episode, log)
                log.periods += 1
                if self.on_period is not None:
                    self.on_period(decision, reward, brain.done)
                self.rt.report({"ev": "period", "episode": start.episode, "t": brain.t - 1})
        except Behind as why:
            log.abandoned = str(why)
            self._end_run()
            brain.abandon()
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
        decision = brain.decide()
        selected = None
        if decision.action is not None:
            plans = brain.candidates()
            got = await self._tree_run(run_number(episode, t, SELECTION), brain.epos_config(timeout), plans,
                                       brain.goal(), "epos", log)
            selected = got[0] if got is not None else self._fallback_plan()
        flight = brain.flight(selected)
        values = await self._readings(flight, log)
        own = brain.observation_plan(values)
        got = await self._tree_run(run_number(episode, t, OBSERVATION), brain.observation_config(timeout), own,
                                   brain.observation_goal(), "observation", log)
        totals = got[1] if got is not None else own.vector(0)
        return decision, brain.land(totals)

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
        rt = self.rt
        payload = Envelope(rt.keys.swarm, Kind.WORLD, rt.name, rt.incarnation, flight.episode, 0, "", flight.t,
                           flight.to_body()).encode()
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
                    raise EnvelopeRejected("bad-sender", f"readings from {env.sender[:20]}")
                got = Readings.from_body(env.body)
                if (got.episode, got.t) != (flight.episode, flight.t) or got.values.shape != flight.ones.shape:
                    raise EnvelopeRejected("bad-readings", f"episode {got.episode} t {got.t}, {got.values.size} values")
                return got.values
            except EnvelopeRejected as rej:
                rt.reject(rej.reason, rej.detail)
                log.timeout("world-refused")
                if rej.reason == "world-refused" and rej.detail.startswith(WORLD_BEHIND):
                    raise Behind(f"the world: {rej.detail}") from None
                if rej.reason == "world-refused":
                    break  # asking again gets the same answer
        return np.zeros(flight.ones.size)
