"""One agent process: one asyncio loop, one Zenoh session, the runtime state machine in between.

Zenoh has no asyncio API and runs its callbacks on its own threads. A callback here does one
thing: copy the payload to bytes and hand it to the loop with `call_soon_threadsafe`; it never
calls Zenoh (that can deadlock the session) and never touches agent state. Everything else —
decoding, EPOS, puts, timers — happens on the loop, one item at a time, so the state machine
needs no locks, and a bad item is dropped with a counted reason without ending the loop.

The session is opened inside `run_agent` (after any fork) and closed on every path: a session
left open with a callback subscriber keeps the interpreter from exiting.
"""

from __future__ import annotations

import asyncio
import signal
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from dorl_runtime.agent.bridges import ByteBudget, liveliness_bridge, sample_bridge
from dorl_runtime.agent.flight import FlightLoop, FlightTimeouts
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.learning import DroneLearning, LearningError
from dorl_runtime.agent.runtime import AgentData, AgentRuntime
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.logs import get_logger

if TYPE_CHECKING:  # a flying drone's brain (pydantic, the world model): built by the command line
    from dorl_runtime.agent.drone import DroneBrain

_STOP = object()
MAX_PUBLISHERS = 64


@dataclass(frozen=True, slots=True)
class AgentOptions:
    agent: int
    swarm: str
    zenoh: ZenohOptions
    dataset: str | None  # None: a flying drone (its `brain` is given to run_agent)
    max_plans: int | None = None
    incarnation: int = 0  # 0: derived from the clock at start, so a restart is always newer
    epos_timeout_s: float = 1.0
    sync_resend_s: float = 0.5
    flight: FlightTimeouts = FlightTimeouts()
    learn: bool = False  # a learning drone: weights from the learner, transitions to it (agent/learning.py)
    weights_timeout_s: float = 60.0  # bound on fetching the learner's newest weights at start


class ZenohDriver:
    """Turns the runtime's puts and timers into Zenoh puts and loop timers."""

    def __init__(self, session, loop: asyncio.AbstractEventLoop, queue: asyncio.Queue, *,
                 publishers: bool = False) -> None:
        self._session = session
        self._loop = loop
        self._queue = queue
        # Timers are deadlines under one loop timer, armed for the earliest: the core arms and
        # cancels a wait every iteration (a timer handle each, left in the loop's heap until
        # its time came), while a wait that runs out is rare.
        self._deadlines: dict[object, float] = {}
        self._wake: asyncio.TimerHandle | None = None
        self._wake_at = 0.0
        # Block rather than drop when a queue is full: a dropped EPOS message costs a timeout.
        # Not `express`: express messages each take a whole batch of the transmit queue, and
        # bursts (64 agents sharing plans) were lost that way; batching measured no slower.
        self._cc = zenoh.CongestionControl.BLOCK
        # With `publishers`, a publisher per key this process writes to (an agent: its parent's
        # and children's inboxes, its report key): Zenoh then neither parses nor resolves the
        # key on every put, and the router gets a declared key id instead of the string.
        # Bounded: a run touches a few keys; past the bound the oldest is undeclared. The
        # owner undeclares them (`undeclare_publishers`) before it closes the session.
        self._publishers: dict[str, object] | None = {} if publishers else None

    def put(self, key: str, payload: bytes) -> None:
        if self._publishers is None:
            self._session.put(key, payload, congestion_control=self._cc)
            return
        pub = self._publishers.get(key)
        if pub is None:
            if len(self._publishers) >= MAX_PUBLISHERS:
                self._publishers.pop(next(iter(self._publishers))).undeclare()
            pub = self._publishers[key] = self._session.declare_publisher(key, congestion_control=self._cc)
        pub.put(payload)

    def set_timer(self, token, delay: float) -> None:
        at = self._loop.time() + delay
        self._deadlines.pop(token, None)  # re-armed: it goes last, as a new timer would
        self._deadlines[token] = at
        if self._wake is None or at < self._wake_at:
            self._arm(at)

    def cancel_timer(self, token) -> None:
        self._deadlines.pop(token, None)  # the loop timer stays; it re-arms for what is left

    def cancel_all(self) -> None:
        self._deadlines.clear()
        if self._wake is not None:
            self._wake.cancel()
            self._wake = None

    def _arm(self, at: float) -> None:
        if self._wake is not None:
            self._wake.cancel()
        self._wake = self._loop.call_at(at, self._fire)
        self._wake_at = at

    def _fire(self) -> None:
        self._wake = None
        now = self._loop.time()
        due = sorted((at, n, token) for n, (token, at) in enumerate(self._deadlines.items()) if at <= now)
        for _, _, token in due:
            del self._deadlines[token]
        if self._deadlines:
            self._arm(min(self._deadlines.values()))
        for _, _, token in due:  # in deadline order, as separate loop timers would fire
            self._queue.put_nowait(("timer", token))

    def undeclare_publishers(self) -> None:
        while self._publishers:
            self._publishers.popitem()[1].undeclare()


def _sense_via(session, key: str, timeout_s: float):
    """The world's answer to one flight: a get on world/sense, run on a worker thread (a get
    blocks until its replies are in; the loop must go on serving EPOS meanwhile)."""

    def query(payload: bytes) -> bytes | None:
        for reply in session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
        return None

    async def sense(payload: bytes) -> bytes | None:
        return await asyncio.to_thread(query, payload)

    return sense


async def run_agent(opts: AgentOptions, data: AgentData | None = None, brain: DroneBrain | None = None) -> int:
    """Serve as an EPOS agent of a plan dataset or, with a `brain`, as a flying drone."""
    log = get_logger("dorl.agent").bind(agent=opts.agent, swarm=opts.swarm)
    keys = Keys(opts.swarm)
    if brain is not None:
        data = data or AgentData(opts.agent, None, None, tuple(range(brain.U)))
    data = data or AgentData.from_dataset(opts.dataset, opts.agent, opts.max_plans)
    incarnation = opts.incarnation or time.time_ns() // 1000
    loop = asyncio.get_running_loop()
    queue = _Inbox(loop)
    budget = ByteBudget()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, queue.put_nowait, _STOP)

    with open_session(opts.zenoh) as session:
        driver = ZenohDriver(session, loop, queue, publishers=True)
        rt = AgentRuntime(
            data, keys, incarnation, put=driver.put, set_timer=driver.set_timer,
            cancel_timer=driver.cancel_timer, epos_timeout_s=opts.epos_timeout_s,
            sync_resend_s=opts.sync_resend_s,
        )
        declared = []
        flight = learning = None
        if opts.learn:
            learning = DroneLearning(brain, rt, driver.put)
        if brain is not None:
            flight = FlightLoop(brain, rt, _sense_via(session, keys.world_sense(rt.name), opts.flight.sense_s), opts.flight,
                                on_period=learning.on_period if learning else None,
                                on_episode=learning.on_episode if learning else None, take_back=learning is None)
        try:
            if learning is not None:  # weights first: a drone that others see alive can fly
                declared.append(session.declare_subscriber(keys.learn_weights, sample_bridge(loop, queue, "weights", budget)))
                await _fetch_weights(session, keys.learn_latest, learning, opts.weights_timeout_s)
            if flight is not None:
                declared.append(session.declare_subscriber(keys.world_episode, sample_bridge(loop, queue, "world", budget)))
            declared.append(session.declare_subscriber(keys.epos_inbox(rt.name), sample_bridge(loop, queue, "epos", budget)))
            declared.append(session.declare_subscriber(keys.ctl, sample_bridge(loop, queue, "ctl", budget)))
            declared.append(session.declare_subscriber(keys.share_all, sample_bridge(loop, queue, "share", budget)))
            # The token last, after the inbox exists: whoever sees us alive can reach us.
            declared.append(session.liveliness().declare_token(keys.alive(rt.name, incarnation)))
            declared.append(session.liveliness().declare_subscriber(
                keys.alive_all, liveliness_bridge(loop, queue), history=True))
            if brain is not None:
                log.info("drone up", incarnation=incarnation, method=brain.method)
            else:
                log.info("agent up", incarnation=incarnation, plans=len(data.plans), dim=data.plans.dim)
            flying = asyncio.create_task(_fly(flight, log)) if flight is not None else None
            try:
                queue.serve(lambda item: _handle(rt, item, log, flight, learning, budget))
                await queue.stopped
            finally:
                if flying is not None:
                    flying.cancel()
                    await asyncio.gather(flying, return_exceptions=True)
        finally:
            driver.cancel_all()
            try:
                driver.undeclare_publishers()
            except Exception as err:  # the session may already be gone; we are leaving anyway
                log.debug("undeclare failed", error=str(err))
            for d in reversed(declared):
                try:
                    d.undeclare()
                except Exception as err:  # the session may already be gone; we are leaving anyway
                    log.debug("undeclare failed", error=str(err))
    log.info("agent stopped", rejected=dict(rt.meter.rejected))
    return 0


async def _fly(flight: FlightLoop, log) -> None:
    """The flight loop; a bug in one episode is logged and the drone waits for the next."""
    while True:
        try:
            await flight.run()
            return
        except asyncio.CancelledError:
            raise
        except Exception:
            flight.rt.meter.reject("internal-error")
            log.exception("flight loop failed; waiting for the next episode")
            flight.rt.report({"ev": "flight-error", "episode": flight.brain.episode.episode
                              if flight.brain.episode is not None else -1})


async def _fetch_weights(session, key: str, learning: DroneLearning, timeout_s: float) -> None:
    """The learner's newest weights (a get on learn/latest, asked again each second until
    `timeout_s`); LearningError when none came."""

    def query() -> list[bytes]:
        return [bytes(r.ok.payload.to_bytes()) for r in session.get(key, timeout=1.0) if r.ok is not None]

    deadline = time.monotonic() + timeout_s
    while learning.held is None:
        began = time.monotonic()
        if began > deadline:
            raise LearningError(f"no weights from the learner on {key} within {timeout_s:.0f}s (is `dorl learner` up?)")
        for payload in await asyncio.to_thread(query):
            learning.on_weights_payload(payload)
        if learning.held is None:  # no learner answers yet: ask again once a second, not in a tight loop
            await asyncio.sleep(max(0.0, began + 1.0 - time.monotonic()))


class _Inbox:
    """Where the bridges, the timers and the signal handlers hand items to the loop: each is
    handled in the call that hands it over, on the loop, in the order handed over.

    The bridges call `loop.call_soon_threadsafe(inbox.put_nowait, item)`, as they would with
    an asyncio.Queue. Through a Queue every item cost a future and two passes of the loop (the
    put wakes the consumer's task, which runs on the next pass); here it costs one. An echo
    process on the project's 2 cores (Zenoh callback, loop, put) took 310-333 µs of CPU per
    message this way against 317-370 through a Queue. Items that come before `serve`
    (while a drone fetches its weights) wait and are handled first, in order. `_STOP` (a
    signal), or a handler that returns False (the runtime was told to stop), resolves
    `stopped`; what comes after is dropped (the process is leaving).
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.stopped: asyncio.Future = loop.create_future()
        self._handle = None
        self._early: list = []

    def put_nowait(self, item) -> None:
        if self.stopped.done():
            return
        if self._handle is None:
            self._early.append(item)
        elif item is _STOP:
            self.stopped.set_result(None)
        else:
            self._handle(item)

    def serve(self, handle) -> None:
        """Handle what came so far, then each item as it comes; `handle(item)` returns whether
        to go on."""

        def one(item) -> None:
            if not handle(item) and not self.stopped.done():
                self.stopped.set_result(None)

        early, self._early = self._early, []
        for item in early:
            if self.stopped.done():
                return
            if item is _STOP:
                self.stopped.set_result(None)
                return
            one(item)
        self._handle = one


def _handle(rt: AgentRuntime, item, log, flight: FlightLoop | None = None,
            learning: DroneLearning | None = None, budget: ByteBudget | None = None) -> bool:
    """One item from the inbox; False once the runtime was asked to stop."""
    if budget is not None and isinstance(item[-1], bytes):
        if dropped := budget.taken(len(item[-1])):  # counted where the agent's refusals are
            rt.meter.rejected["inbox-full"] += dropped
    try:
        kind = item[0]
        if kind == "world" and flight is not None:
            rt.meter.received(item[1], len(item[2]))
            flight.on_episode_payload(item[2])
        elif kind == "weights" and learning is not None:
            rt.meter.received(item[1], len(item[2]))
            learning.on_weights_payload(item[2])
        elif kind == "alive":
            rt.on_liveliness(item[1], item[2])
        elif kind == "timer":
            rt.on_timer(item[1])
        else:
            rt.on_payload(kind, item[1], item[2])
    except Exception:  # our own bug on one item: log it loudly, count it, keep serving
        rt.meter.reject("internal-error")
        log.exception("internal error while handling an item", kind=item[0])
    return not rt.stop_requested
