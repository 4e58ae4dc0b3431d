"""The world service over Zenoh: one asyncio loop, one session, the `WorldCore` in between.

    dorl/<swarm>/world/ctl      in:  WorldCommand from the orchestrator (envelope CTL from "ctl")
    dorl/<swarm>/world/episode  out: EpisodeStart to every drone (envelope WORLD from "world")
    dorl/<swarm>/world/sense    queryable: a drone's Flight in (envelope WORLD from its id), its
                                Readings or a refusal back, to that drone only
    dorl/<swarm>/world/report   out: {"ev": "episode-started" | "period" | "episode" | "resumed", ...} (REPORT)
    dorl/<swarm>/alive/*/*      in:  the drones' liveliness (who can still fly)
    dorl/<swarm>/world/alive/<incarnation>  liveliness token, declared last

`WorldService` turns payloads into core calls and core results into puts, timers and replies; it
holds no Zenoh object, so its tests drive it in memory. `run_world` is the driver. Zenoh calls
back on its own threads: the callbacks copy the payload and hand it, with the query object to
answer, to the loop (`call_soon_threadsafe`) and do nothing else. The loop answers each query
inside `with query:`, which finalizes it (zenoh-python 1.x sends a query's final response only
when the Query is dropped; a callback returning does not drop it), so a querier never waits out
its timeout on a query that was answered.

A period closes when every drone that can still fly has flown, when a flight of the next period
arrives, or `period_timeout_s` after its first flight (in an episode resumed from the state file,
after it opened). Who can still fly comes from the drones' liveliness: a drone whose token was
seen and is gone — at the episode start, or since — is not waited for in that episode (a drone
never seen is: the timeout covers it). Every payload is handled on its own: a bad one is counted
by reason (logged the first times, then sparsely), answered with a refusal if it was a query,
and the loop goes on.

With a state file (`dorl world --state FILE`, core.py's `WorldState`) the service writes the
core's snapshot at every episode start and period close, and each accepted flight before its
reply goes out. At start, `resume_core` picks up the episode the file holds and `resumed()`
reports `{"ev": "resumed", "episode", "t"}`; the period goes on when the drones ask again.
"""

from __future__ import annotations

import asyncio
import signal
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from dorl_runtime.agent.bridges import ByteBudget, liveliness_bridge, query_bridge, sample_bridge
from dorl_runtime.agent.commands import CTL_SENDER
from dorl_runtime.agent.envelope import MAX_PAYLOAD, Envelope, EnvelopeRejected, Kind, open_envelope, pack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import Membership
from dorl_runtime.agent.process import ZenohDriver
from dorl_runtime.agent.world_protocol import (
    WORLD_SENDER, Readings, Rejoin, Whereabouts, WorldCommand, refusal_body, sense_request,
)
from dorl_runtime.agent.zconf import ZenohOptions, open_session
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.world import WorldError
from dorl_runtime.logs import get_logger
from dorl_runtime.world.core import ClosedPeriod, WorldCore, WorldCoreError, WorldState, WorldStateError

_STOP = object()
COMM_KINDS = ("episode", "sense", "report", "ctl")
MAX_DRONE_ID = 10**9  # a sender id longer than 9 digits is no drone of ours


@dataclass(frozen=True, eq=False)
class WorldOptions:
    swarm: str
    zenoh: ZenohOptions
    cfg: ScenarioConfig  # its split is the one episodes fly: eval to fly, train to train
    values: np.ndarray  # the testbed's V[t, n, s]
    period_timeout_s: float = 10.0  # after a period's first flight, close it with whoever flew
    incarnation: int = 0  # 0: from the clock at start, so a restarted world is always newer
    state: str | None = None  # the state file: written as episodes go, resumed from at start

    def __post_init__(self) -> None:
        if not self.period_timeout_s > 0:
            raise ValueError(f"period_timeout_s={self.period_timeout_s}: must be above 0 seconds")


class WorldMeter:
    """Messages and payload bytes (envelope included) the world sent and received, by key kind."""

    def __init__(self) -> None:
        self.sent: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.received: dict[str, list[int]] = defaultdict(lambda: [0, 0])

    def count(self, table: dict[str, list[int]], kind: str, nbytes: int) -> None:
        row = table[kind]
        row[0] += 1
        row[1] += nbytes

    def snapshot(self) -> dict:
        return {"sent": {k: list(v) for k, v in self.sent.items()},
                "received": {k: list(v) for k, v in self.received.items()}}


class WorldService:
    """Payloads in, core calls, puts/timers/replies out; no Zenoh, no clock."""

    def __init__(
        self, core: WorldCore, keys: Keys, incarnation: int, *, put: Callable[[str, bytes], None],
        set_timer: Callable[[object, float], None], cancel_timer: Callable[[object], None],
        period_timeout_s: float = 10.0, state: WorldState | None = None,
    ) -> None:
        self.core, self.keys, self.incarnation = core, keys, incarnation
        self.state = state
        self.alive = Membership()  # the drones' live incarnations, from liveliness
        self._gone: set[int] = set()  # drones seen alive whose token has gone since
        self._put, self._set_timer, self._cancel_timer = put, set_timer, cancel_timer
        self.period_timeout_s = period_timeout_s
        self.meter = WorldMeter()  # of the current episode (reset when one starts)
        self.rejected: Counter[str] = Counter()  # payloads that were not messages, since start
        self.stop_requested = False
        self._timer: tuple | None = None  # ("period", episode, t) of the open period's timeout
        self._reported: int | None = None  # the last episode whose report was sent
        # an episode this world resumed from its state file: its drones may have flown on while no
        # world served (and ask nothing more), so each of its periods times out from its opening
        self._resumed: int | None = None
        self.log = get_logger("dorl.world").bind(swarm=keys.swarm)

    # --- inputs ---------------------------------------------------------------------------------

    def on_ctl(self, payload: bytes) -> None:
        """A sample on world/ctl; remote input never raises."""
        nbytes = len(payload)
        try:
            env = open_envelope(payload, self.keys.swarm)
            if env.kind is not Kind.CTL or env.sender != CTL_SENDER:
                raise EnvelopeRejected("bad-sender", f"{env.kind.name} from {env.sender[:20]} on world/ctl")
            cmd = WorldCommand.from_body(env.body)
        except EnvelopeRejected as rej:
            self.meter.count(self.meter.received, "ctl", nbytes)
            self.reject(rej.reason, rej.detail)
            return
        if cmd.cmd == "stop":
            self.meter.count(self.meter.received, "ctl", nbytes)
            self.stop_requested = True
            return
        self._on_episode(cmd, nbytes)

    def on_sense(self, payload: bytes, key: str | None = None) -> bytes:
        """A query on world/sense/<drone> (`key`, as the driver got it): the reply payload (readings
        or a refusal); never raises for anything the querier sent. The flight counts as drone k's
        only on k's own key (the router lets only k's user query there, agent/roles.py) and in
        k's current lifetime."""
        self.meter.count(self.meter.received, "sense", len(payload))
        try:
            env = open_envelope(payload, self.keys.swarm)
            if env.kind is not Kind.WORLD:
                raise EnvelopeRejected("bad-kind", f"{env.kind.name} on world/sense")
            if not env.sender.isdigit() or int(env.sender) >= MAX_DRONE_ID:
                raise EnvelopeRejected("bad-sender", f"{env.sender[:20]!r} is not a drone id")
            if key is not None and Keys.last_chunk(key) != env.sender:
                raise EnvelopeRejected("sender-mismatch", f"drone {env.sender[:20]} on {key[-40:]}")
            known = self.alive.incarnation(env.sender)
            if known is not None and env.incarnation < known:
                raise EnvelopeRejected("stale-incarnation", f"drone {env.sender} incarnation {env.incarnation} < {known}")
            flight = sense_request(env.body)
        except EnvelopeRejected as rej:
            self.reject(rej.reason, rej.detail)
            return self._reply(-1, -1, refusal_body(-1, -1, f"{rej.reason}: {rej.detail}"))
        if isinstance(flight, Rejoin):
            return self._rejoin(int(env.sender), flight)
        got = self.core.on_flight(int(env.sender), flight)
        # the reply first: the last flight's reply belongs to the episode the report then meters
        if isinstance(got, Readings):
            reply = self._reply(got.episode, got.t, got.to_body())
        else:
            reply = self._reply(flight.episode, flight.t, refusal_body(flight.episode, flight.t, got))
        self._after_flights()
        return reply

    def _rejoin(self, drone: int, req: Rejoin) -> bytes:
        got = self.core.rejoin(drone, req.episode, req.t)
        if isinstance(got, str):
            self.log.warning("rejoin refused", drone=drone, episode=req.episode, t=req.t, reason=got)
            return self._reply(req.episode, req.t, refusal_body(req.episode, req.t, got))
        start, station = got
        self.log.info("drone rejoins", drone=drone, episode=req.episode, t=req.t, station=station)
        self._persist()
        return self._reply(req.episode, req.t, Whereabouts(req.episode, req.t, station, start).to_body())

    def on_liveliness(self, key: str, deleted: bool) -> None:
        """A drone's token came or went (`alive/<id>/<incarnation>`); a drone that leaves flies no
        more in the current episode, one that comes back flies from the next."""
        parsed = self.keys.parse_alive(key)
        if parsed is None or not parsed[0].isdigit() or int(parsed[0]) >= MAX_DRONE_ID:
            self.reject("bad-liveliness-key", key)
            return
        drone, inc = int(parsed[0]), parsed[1]
        if not deleted:
            if self.alive.put(str(drone), inc):
                self._gone.discard(drone)
            return
        if not self.alive.delete(str(drone), inc):
            return  # a repeated DELETE, or one of an incarnation already replaced
        self._gone.add(drone)
        if self.core.depart(drone):
            st = self.core.state
            self.log.info("drone gone", drone=drone, episode=st.episode, t=st.t)
            self._after_flights()

    def on_timer(self, token) -> None:
        if token != self._timer:
            return  # a timeout of a period that has closed since
        self._timer = None
        _, episode, t = token
        st = self.core.state
        if (st.episode, st.t) == (episode, t) and not st.done:
            self.core.close_period("timeout")
            self._after_flights()

    def internal_error_reply(self) -> bytes:
        """What a querier gets when the world itself failed on its query (counted)."""
        self.reject("internal-error")
        return self._reply(-1, -1, refusal_body(-1, -1, "internal-error: the world failed on this flight"))

    # --- episodes and periods -------------------------------------------------------------------

    def _on_episode(self, cmd: WorldCommand, nbytes: int) -> None:
        current = self.core.current_start
        if current is not None and (cmd.episode, cmd.seed) == (current.episode, current.seed):
            # the orchestrator asks again (a drone joined late, or a put was lost): same start again
            self.meter.count(self.meter.received, "ctl", nbytes)
            self._put_world(self.keys.world_episode, "episode", current.episode, current.to_body())
            return
        before = self.core.state
        try:
            start = self.core.start_episode(cmd.episode, cmd.seed, absent=self._gone)
        except WorldCoreError as err:
            self.meter.count(self.meter.received, "ctl", nbytes)
            self.reject("stale-episode", str(err))
            return
        if before.episode is not None and not before.done:
            self.log.warning("episode abandoned", episode=before.episode, t=before.t, by=cmd.episode)
        self._cancel_period_timer()
        self.meter = WorldMeter()
        self.meter.count(self.meter.received, "ctl", nbytes)
        self._persist()  # before any drone hears of it: a start that went out is on disk
        self._put_world(self.keys.world_episode, "episode", start.episode, start.to_body())
        self.report(start.episode, {
            "ev": "episode-started", "episode": start.episode, "seed": start.seed, "start": start.start,
            "periods": start.periods, "drones": len(start.drones), "absent": sorted(self._gone),
        })
        self.log.info("episode started", episode=start.episode, seed=start.seed, start=start.start)
        self._after_flights()  # every drone gone: the episode has closed already

    def resumed(self) -> None:
        """The core was restored from the state file (`resume_core`): say so, and go on from there."""
        self._persist()
        st = self.core.state
        self._resumed = st.episode
        self.report(st.episode, {"ev": "resumed", "episode": st.episode, "t": st.t, "done": st.done,
                                 "flown": sorted(st.flown), "departed": sorted(st.departed)})
        self.log.info("episode resumed", episode=st.episode, t=st.t, flown=len(st.flown))
        self._after_flights()  # an episode that had ended is reported again: its report may be lost

    def _persist(self) -> None:
        if self.state is None:
            return
        snapshot, entries = self.core.take_persist()
        if snapshot is not None:
            self.state.save(snapshot)
        else:
            self.state.append(entries)

    def _after_flights(self) -> None:
        """Write the state, report the periods that closed and the episode if it is over, and keep
        the open period's timeout running from its first flight."""
        self._persist()
        for closed in self.core.take_closed():
            self._cancel_period_timer()
            self._report_period(closed)
        st = self.core.state
        if st.done:
            if st.episode is not None and st.episode != self._reported:
                self._reported = st.episode
                self._report_episode()
            return
        if (st.flown or st.episode == self._resumed) and self._timer is None:
            self._timer = ("period", st.episode, st.t)
            self._set_timer(self._timer, self.period_timeout_s)

    def _cancel_period_timer(self) -> None:
        if self._timer is not None:
            self._cancel_timer(self._timer)
            self._timer = None

    def _report_period(self, closed: ClosedPeriod) -> None:
        if closed.missing:
            self.log.info("period closed", episode=closed.episode, t=closed.t, reason=closed.reason,
                          missing=len(closed.missing))
        self.report(closed.episode, {"ev": "period", **closed.report()})

    def _report_episode(self) -> None:
        summary = self.core.summary()
        self.report(summary["episode"], {"ev": "episode", **summary, "meter": self.meter.snapshot(),
                                         "rejected": dict(self.rejected)})
        self.log.info("episode over", episode=summary["episode"], overall=summary["metrics"]["overall"],
                      missing=sum(len(m) for m in summary["missing"].values()))

    # --- outputs --------------------------------------------------------------------------------

    def _envelope(self, kind: Kind, run: int, iteration: int, body: bytes) -> bytes:
        return Envelope(self.keys.swarm, kind, WORLD_SENDER, self.incarnation, run, 0, "", iteration, body).encode()

    def _put_world(self, key: str, kind: str, run: int, body: bytes) -> None:
        payload = self._envelope(Kind.WORLD, run, -1, body)
        self.meter.count(self.meter.sent, kind, len(payload))
        self._put(key, payload)

    def _reply(self, episode: int, t: int, body: bytes) -> bytes:
        payload = self._envelope(Kind.WORLD, max(episode, -1), max(t, -1), body)
        self.meter.count(self.meter.sent, "sense", len(payload))
        return payload

    def report(self, episode: int, body: dict) -> None:
        payload = self._envelope(Kind.REPORT, episode, -1, pack_map(body))
        self.meter.count(self.meter.sent, "report", len(payload))
        self._put(self.keys.world_report, payload)

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejected[reason] += 1
        n = self.rejected[reason]
        # every reason the first few times, then sparsely: a flood must not become a log flood
        if n <= 3 or n % 1000 == 0:
            self.log.warning("rejected", reason=reason, detail=detail[:120], count=n)


def resume_core(core: WorldCore, state: WorldState | None) -> bool:
    """Restore a fresh core from the state file, if there is one; WorldStateError (a WorldError)
    naming the file when it cannot be resumed."""
    if state is None:
        return False
    loaded = state.load()
    if loaded is None:
        return False
    try:
        core.restore(*loaded)
    except WorldStateError as err:
        raise WorldStateError(f"{state.path}: {err}") from None
    return True


def check_start_fits(core: WorldCore) -> None:
    """Refuse, at start, a map whose EpisodeStart no drone could open (its envelope limit)."""
    K, N, S = core.world_shape
    need = 8 * (K * N * S + N * (K + 1)) + 1024  # the history and the model, plus the map's keys
    if need > MAX_PAYLOAD:
        raise WorldError(
            f"an episode start on this map ({N} cells × {S} slots × {K} past periods) takes {need} bytes, "
            f"more than the {MAX_PAYLOAD} a drone accepts: use a smaller grid or fewer timeslots"
        )


# --- the Zenoh driver ---------------------------------------------------------------------------


async def run_world(opts: WorldOptions) -> int:
    log = get_logger("dorl.world").bind(swarm=opts.swarm)
    keys = Keys(opts.swarm)
    core = WorldCore(opts.cfg, opts.values)
    check_start_fits(core)
    state = WorldState(opts.state) if opts.state is not None else None
    resumed = resume_core(core, state)  # before joining: a state that cannot be resumed is refused
    incarnation = opts.incarnation or time.time_ns() // 1000
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()
    budget = ByteBudget()  # flights and commands waiting for the loop, bounded in bytes
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, queue.put_nowait, _STOP)

    with open_session(opts.zenoh) as session:
        driver = ZenohDriver(session, loop, queue)
        service = WorldService(
            core, keys, incarnation, put=driver.put, set_timer=driver.set_timer,
            cancel_timer=driver.cancel_timer, period_timeout_s=opts.period_timeout_s, state=state,
        )
        declared = []
        try:
            if resumed:
                service.resumed()
            declared.append(session.declare_subscriber(keys.world_ctl, sample_bridge(loop, queue, "ctl", budget)))
            # before the queryable: a drone's flight is answered only once its departure would be seen
            declared.append(session.liveliness().declare_subscriber(
                keys.alive_all, liveliness_bridge(loop, queue), history=True))
            declared.append(session.declare_queryable(keys.world_sense_all, query_bridge(loop, queue, "sense", budget)))
            # The token last, after the queryable exists: whoever sees the world alive can fly.
            declared.append(session.liveliness().declare_token(keys.world_alive(incarnation)))
            log.info("world up", incarnation=incarnation, drones=opts.cfg.drones, periods=opts.cfg.periods,
                     split=opts.cfg.split, cells=core.world.N, slots=core.world.S)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(_serve(service, keys, queue, log, budget))
        finally:
            driver.cancel_all()
            _drop_waiting_queries(queue)
            for d in reversed(declared):
                try:
                    d.undeclare()
                except Exception as err:  # the session may already be gone; we are leaving anyway
                    log.debug("undeclare failed", error=str(err))
    log.info("world stopped", rejected=dict(service.rejected), refused=dict(core.refused))
    return 0


async def _serve(service: WorldService, keys: Keys, queue: asyncio.Queue, log,
                 budget: ByteBudget | None = None) -> None:
    while not service.stop_requested:
        item = await queue.get()
        if item is _STOP:
            return
        kind = item[0]
        if budget is not None and kind in ("sense", "ctl"):
            if dropped := budget.taken(len(item[1] if kind == "sense" else item[2])):
                service.rejected["inbox-full"] += dropped
        if kind == "sense":
            _answer(service, keys, item[1], item[2], log)
            continue
        try:
            if kind == "ctl":
                service.on_ctl(item[2])
            elif kind == "alive":
                service.on_liveliness(item[1], item[2])
            elif kind == "timer":
                service.on_timer(item[1])
        except Exception:  # our own bug on one item: log it loudly, count it, keep serving
            service.reject("internal-error")
            log.exception("internal error while handling an item", kind=kind)


def _answer(service: WorldService, keys: Keys, payload: bytes, query, log) -> None:
    """Reply to one query and finalize it, whatever happens while handling it."""
    with query:
        try:
            reply = service.on_sense(payload, str(query.key_expr))
        except Exception:  # our own bug on one flight: the drone still gets an answer
            log.exception("internal error while answering a flight")
            reply = service.internal_error_reply()
        try:
            query.reply(query.key_expr, reply)
        except zenoh.ZError as err:  # the querier is gone (timed out, or left): nothing to answer
            service.reject("reply-failed", str(err))


def _drop_waiting_queries(queue: asyncio.Queue) -> None:
    while not queue.empty():
        item = queue.get_nowait()
        if item is not _STOP and item[0] == "sense":
            item[2].drop()
