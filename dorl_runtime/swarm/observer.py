"""The orchestrator's own Zenoh session: agents' reports in, control commands out.

Zenoh calls back on its own threads; the callback only hands the sample to the loop, where one
task opens every report and passes it to whoever listens (`listen`): the view of every agent is
kept here, so `wait_formed` can tell when all agents see the same members.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Callable

import zenoh

from dorl_runtime.agent.bridges import ByteBudget
from dorl_runtime.agent.commands import CTL_SENDER
from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import digest
from dorl_runtime.agent.world_protocol import WORLD_SENDER, WorldCommand
from dorl_runtime.agent.zconf import Credentials, ZenohOptions, open_session
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.spec import SwarmError

log = get_logger("dorl.swarm")


async def next_within(q: asyncio.Queue, timeout: float):
    """The next item, or None after `timeout`. Not `wait_for`: on 3.11 it can swallow a
    cancellation (Ctrl-C) that arrives as the item does, and reports arrive all the time."""
    try:
        async with asyncio.timeout(timeout):
            return await q.get()
    except TimeoutError:
        return None


class SwarmObserver:
    """Watches one swarm's reports and sends it commands; never carries EPOS traffic."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.session = None
        self.views: dict[int, tuple[int, str]] = {}  # agent → (members, digest) as last reported
        self.view_seen: dict[int, float] = {}  # agent → when (monotonic) its last view arrived
        self.sparse: dict[int, bool] = {}  # agent → whether its plans are sparse (cost model)
        # agent → (the tree run it holds, -1 before its first; messages it rejected so far), from
        # its reports' envelope and body, and when (monotonic) the last of them arrived
        self.runs: dict[int, tuple[int, int]] = {}
        self.runs_seen: dict[int, float] = {}
        # agent → the newest incarnation it reported from: an older lifetime's report is a replay
        self.incarnations: dict[int, int] = {}
        self.refused: Counter = Counter()  # reports refused, by reason
        self._budget = ByteBudget()  # reports waiting for the loop, bounded in bytes
        self._samples: asyncio.Queue = asyncio.Queue()
        self._listeners: list[asyncio.Queue] = []
        self._subs: list = []
        self._pump: asyncio.Task | None = None

    def open(self, endpoint: str, credentials: Credentials | None, lease_ms: int) -> None:
        """Connect to the router and start reading reports (call from the running loop)."""
        self.session = open_session(ZenohOptions(
            mode="client", connect=(endpoint,), lease_ms=lease_ms, credentials=credentials,
        ))
        loop = asyncio.get_running_loop()

        def on_report(sample) -> None:
            payload = bytes(sample.payload.to_bytes())
            if not self._budget.admit(len(payload)):  # a flood of reports must not grow the orchestrator
                return
            try:
                loop.call_soon_threadsafe(self._samples.put_nowait, (str(sample.key_expr), payload))
            except RuntimeError:
                pass

        self._subs.append(self.session.declare_subscriber(self.keys.report_all, on_report))
        self._subs.append(self.session.declare_subscriber(self.keys.world_report, on_report))
        self._pump = asyncio.create_task(self._pump_reports())

    # --- reports --------------------------------------------------------------------------------

    def listen(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue()
        self._listeners.append(q)
        return q

    def unlisten(self, q: asyncio.Queue) -> None:
        if q in self._listeners:
            self._listeners.remove(q)

    async def _pump_reports(self) -> None:
        while True:
            key, payload = await self._samples.get()
            if dropped := self._budget.taken(len(payload)):
                self.refused["inbox-full"] += dropped
            try:
                env = open_envelope(payload, self.keys.swarm)
                if env.kind is not Kind.REPORT:
                    raise EnvelopeRejected("bad-kind", env.kind.name)
                if key == self.keys.world_report:
                    if env.sender != WORLD_SENDER:
                        raise EnvelopeRejected("bad-sender", f"{env.sender[:20]} on world/report")
                    body = unpack_map(env.body, {"ev": str})
                    body["world"] = True  # listeners tell the world's reports from the agents' by it
                    for q in self._listeners:
                        q.put_nowait(body)
                    continue
                body = unpack_map(env.body, {"ev": str, "agent": int})
                self._check_agent_report(key, env, body)
            except EnvelopeRejected as rej:
                self.refused[rej.reason] += 1
                if self.refused[rej.reason] <= 3:
                    log.warning("report rejected", key=key, reason=rej.reason, detail=rej.detail[:80])
                continue
            rejected = body.get("rejected")
            self.runs[body["agent"]] = (env.run, rejected if type(rejected) is int else 0)
            self.runs_seen[body["agent"]] = time.monotonic()
            if body["ev"] == "view" and isinstance(body.get("digest"), str):
                self.views[body["agent"]] = (body.get("members", 0), body["digest"])
                self.view_seen[body["agent"]] = time.monotonic()
                if isinstance(body.get("sparse"), bool):
                    self.sparse[body["agent"]] = body["sparse"]
            for q in self._listeners:
                q.put_nowait(body)

    def _check_agent_report(self, key: str, env, body: dict) -> None:
        """A report is agent k's only on k's key (the router lets only k's user write there), with k
        as its sender and in k's newest lifetime."""
        agent = body["agent"]
        if env.sender != Keys.last_chunk(key) or env.sender != str(agent):
            raise EnvelopeRejected("sender-mismatch", f"agent {agent} as {env.sender[:20]} on {key[-40:]}")
        newest = self.incarnations.get(agent, -1)
        if env.incarnation < newest:
            raise EnvelopeRejected("stale-incarnation", f"agent {agent} incarnation {env.incarnation} < {newest}")
        self.incarnations[agent] = env.incarnation

    async def wait_formed(self, agents: list[int], timeout: float, exited: Callable[[], list[str]],
                          fresh: bool = False) -> None:
        """Until every listed agent reports the same view: exactly these agents. `fresh`: only
        views reported after this call began count (each agent is asked for its view now)."""
        want = digest(agents)
        since = time.monotonic() if fresh else float("-inf")

        def formed(a: int) -> bool:
            return self.views.get(a, (0, ""))[1] == want and self.view_seen.get(a, since) >= since

        deadline = time.monotonic() + timeout
        q = self.listen()
        try:
            if fresh:
                self.ctl({"cmd": "status"})
            while True:
                if all(formed(a) for a in agents):
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    behind = [a for a in agents if not formed(a)]
                    raise SwarmError(f"swarm did not form within {timeout:.0f}s: agents {behind[:10]} "
                                     f"have another view; exited: {exited()[:10]}")
                if not any(a in self.views for a in agents):
                    self.ctl({"cmd": "status"})  # agents that started before our subscriber
                if await next_within(q, min(left, 1.0)) is None:
                    self.ctl({"cmd": "status"})
        finally:
            self.unlisten(q)

    async def ask_runs(self, agents: list[int], timeout: float) -> dict[int, tuple[int, int]]:
        """Every listed agent's (last run, rejected so far) from a report that arrived after this
        call began (each is asked for its status, again every second); those that answer within
        `timeout`."""
        since = time.monotonic()

        def waiting() -> list[int]:
            return [a for a in agents if self.runs_seen.get(a, since - 1) < since]

        deadline = since + timeout
        q = self.listen()
        try:
            while waiting() and (left := deadline - time.monotonic()) > 0:
                self.ctl({"cmd": "status"})
                end = time.monotonic() + min(left, 1.0)
                while waiting() and (wait := end - time.monotonic()) > 0:
                    await next_within(q, wait)
            late = set(waiting())
            return {a: self.runs[a] for a in agents if a in self.runs and a not in late}
        finally:
            self.unlisten(q)

    # --- commands -------------------------------------------------------------------------------

    def ctl(self, body: dict, run: int = -1) -> None:
        env = Envelope(self.keys.swarm, Kind.CTL, CTL_SENDER, 0, run, 0, "", -1, pack_map(body))
        self.session.put(self.keys.ctl, env.encode(), congestion_control=zenoh.CongestionControl.BLOCK)

    def world_ctl(self, command: WorldCommand) -> None:
        """A command to the world service of a flying swarm (start an episode, stop)."""
        env = Envelope(self.keys.swarm, Kind.CTL, CTL_SENDER, 0, command.episode, 0, "", -1, command.to_body())
        self.session.put(self.keys.world_ctl, env.encode(), congestion_control=zenoh.CongestionControl.BLOCK)

    async def wait_world(self, timeout: float, exited: Callable[[], list[str]]) -> None:
        """Until the world service's liveliness token is seen (it declares it last, once it serves)."""
        deadline = time.monotonic() + timeout

        def alive() -> bool:
            return any(r.ok is not None for r in self.session.liveliness().get(self.keys.world_alive_all, timeout=1.0))

        while not await asyncio.to_thread(alive):
            if time.monotonic() > deadline:
                raise SwarmError(f"the world service did not come up within {timeout:.0f}s; exited: {exited()[:10]}")

    # --- close ----------------------------------------------------------------------------------

    async def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            try:
                await self._pump
            except (asyncio.CancelledError, Exception):
                pass
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
