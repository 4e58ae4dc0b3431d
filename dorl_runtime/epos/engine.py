"""Run U agent cores in one process over an in-memory bus, on a simulated clock.

Delivery is deterministic (a time-ordered queue, ties in send order). For tests the bus can lose,
delay (and so reorder) and duplicate messages, all from its own seeded generator; lost messages
arrive later anyway (`redeliver`) or only through the cores' timeout resends. A crashed agent
stops answering; the engine then plays the membership service: when a core reports it stalled
on a crashed agent, every survivor gets a new view without it.

Every message goes through the wire encoding (`wire.py`) and back, so the byte counts are real.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from dorl_runtime.epos import wire
from dorl_runtime.epos.core import EposAgent
from dorl_runtime.epos.messages import (
    CancelTimer, Deliver, Finished, GlobalResponse, MembershipChanged, PlanSelected, Rejected, Send,
    SetTimer, Stalled, Start, TimerFired,
)
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult


@dataclass(frozen=True, slots=True)
class Faults:
    """Message faults of the in-memory bus (probabilities per transmission, times in seconds)."""

    drop: float = 0.0
    redeliver: bool = True  # a dropped message still arrives, `redeliver_after` later
    redeliver_after: float = 0.05
    duplicate: float = 0.0
    delay: float = 0.0  # extra latency drawn uniformly from [0, delay]: reorders messages
    latency: float = 0.001
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate"):
            p = getattr(self, name)
            if not 0 <= p < 1:
                raise ValueError(f"{name} must be in [0, 1), got {p}")
        if self.delay < 0 or self.latency <= 0 or self.redeliver_after <= 0:
            raise ValueError("delay must be >= 0, latency and redeliver_after > 0")


@dataclass(slots=True)
class BusStats:
    sent: int = 0  # messages the cores sent (resends included)
    bytes: int = 0
    delivered: int = 0
    dropped: int = 0
    duplicated: int = 0
    rejected: int = 0
    stalls: int = 0
    views: int = 0


class CoreEngine:
    """Drives the cores of one problem to the end of the run."""

    def __init__(self, problem: EposProblem, config: EposConfig, *, faults: Faults | None = None,
                 crashes: Mapping[int, float] | None = None, run: int = 0, encode: bool = True,
                 max_events: int = 10_000_000, warm_views: bool = False) -> None:
        if crashes and config.timeout is None:
            raise ValueError("crashes need config.timeout so the survivors notice")
        self.problem, self.config = problem, config
        self.faults = faults or Faults()
        self.crashes = dict(crashes or {})
        self.encode = encode
        self.max_events = max_events
        self.warm_views = warm_views
        self.stats = BusStats()
        all_sparse = all(p.sparse for p in problem.plans)
        members = problem.ids
        self.agents = {
            aid: EposAgent.for_agent(aid, plans, config=config, goal=problem.goal, ids=members,
                                     all_sparse=all_sparse, run=run)
            for aid, plans in zip(problem.ids, problem.plans)
        }
        self._queue: list = []
        self._seq = itertools.count()
        self._now = 0.0
        self._rng = np.random.default_rng(self.faults.seed)
        self._timers: dict[tuple[int, object], int] = {}
        self._dead: set[int] = set()
        self._members = tuple(members)
        self._epoch = 0
        self._selected: dict[int, dict[int, int]] = {}
        self._responses: dict[int, tuple[GlobalResponse, tuple[int, ...]]] = {}  # with the view's members
        self._finished: set[int] = set()

    def run(self) -> EposResult:
        t0 = time.perf_counter()
        for aid, at in self.crashes.items():
            self._push(at, "crash", aid, None)
        for aid, agent in self.agents.items():
            self._apply(aid, agent.handle(Start(self._now)))
        events = 0
        while self._queue and len(self._finished) < len(self._members):
            events += 1
            if events > self.max_events:
                raise RuntimeError(f"the run did not finish within {self.max_events} events")
            at, _, kind, aid, payload = heapq.heappop(self._queue)
            self._now = at
            if kind == "crash":
                self._dead.add(aid)
                continue
            if aid in self._dead:
                continue
            if kind == "msg":
                msg = wire.decode(payload) if self.encode else payload
                self.stats.delivered += 1
                self._apply(aid, self.agents[aid].handle(Deliver(msg, at)))
            elif kind == "timer":
                key, token = payload
                if self._timers.get((aid, key)) == token:
                    del self._timers[(aid, key)]
                    self._apply(aid, self.agents[aid].handle(TimerFired(key, at)))
        if len(self._finished) < len(self._members):
            raise RuntimeError("the run stalled: agents are waiting and nothing is in flight (set a timeout)")
        return self._result(time.perf_counter() - t0)

    # --- effects ------------------------------------------------------------------------------

    def _apply(self, aid: int, effects) -> None:
        for eff in effects:
            if isinstance(eff, Send):
                self._send(eff)
            elif isinstance(eff, SetTimer):
                token = next(self._seq)
                self._timers[(aid, eff.key)] = token
                self._push(self._now + eff.delay, "timer", aid, (eff.key, token))
            elif isinstance(eff, CancelTimer):
                self._timers.pop((aid, eff.key), None)
            elif isinstance(eff, PlanSelected):
                self._selected.setdefault(eff.iteration, {})[eff.agent] = eff.plan
            elif isinstance(eff, GlobalResponse):
                self._responses[eff.iteration] = (eff, self._members)
            elif isinstance(eff, Finished):
                self._finished.add(eff.agent)
            elif isinstance(eff, Rejected):
                self.stats.rejected += 1
            elif isinstance(eff, Stalled):
                self.stats.stalls += 1
                if self._dead & set(eff.missing):
                    self._change_view()

    def _send(self, eff: Send) -> None:
        payload = wire.encode(eff.message) if self.encode else eff.message
        self.stats.sent += 1
        if self.encode:
            self.stats.bytes += len(payload)
        f = self.faults
        at = self._now + f.latency + (self._rng.uniform(0, f.delay) if f.delay else 0.0)
        if f.drop and self._rng.random() < f.drop:
            self.stats.dropped += 1
            if not f.redeliver:
                return
            at += f.redeliver_after
        self._push(at, "msg", eff.to, payload)
        if f.duplicate and self._rng.random() < f.duplicate:
            self.stats.duplicated += 1
            self._push(at + f.latency + self._rng.uniform(0, f.delay + f.latency), "msg", eff.to, payload)

    def _change_view(self) -> None:
        survivors = tuple(m for m in self._members if m not in self._dead)
        self._members = survivors
        self._epoch += 1
        self.stats.views += 1
        for m in self._dead:
            self._finished.add(m)
        # restart from the earliest unfinished iteration so no survivor skips one
        resume = min(self.agents[m].iteration for m in survivors)
        event = MembershipChanged(self._epoch, survivors, resume, self._now, warm=self.warm_views)
        for m in survivors:
            self._apply(m, self.agents[m].handle(event))

    def _push(self, at: float, kind: str, aid: int, payload) -> None:
        heapq.heappush(self._queue, (at, next(self._seq), kind, aid, payload))

    # --- result -------------------------------------------------------------------------------

    def _result(self, wall: float) -> EposResult:
        res = EposResult(engine="cores", messages=self.stats.sent, bytes=self.stats.bytes, wall_s=wall)
        model = self.problem.model(self.config)
        last: dict[int, int] = {}
        for it in sorted(self._responses):
            g, members = self._responses[it]
            last.update(self._selected.get(it, {}))
            chosen = [last.get(aid, -1) if aid in members else -1 for aid in self.problem.ids]
            res.record(model, g.response, g.dsum, g.dsq, g.agents, chosen)
        return res


def run_cores(problem: EposProblem, config: EposConfig, **kwargs) -> EposResult:
    return CoreEngine(problem, config, **kwargs).run()
