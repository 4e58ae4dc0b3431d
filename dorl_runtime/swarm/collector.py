"""One run as the orchestrator sees it: the run command out, the agents' reports in, a `RunReport`.

The command is sent again every second until every agent has started (an agent that has it
refuses the repeat as a stale run). The run is complete when every member the root names in
its `done` report is done; it is reported incomplete when `run_timeout_s` passes first. While
the run goes on, the root's `iteration` reports trigger the faults due at an iteration, and
the survivors' `detect` and `resume` reports time each fault's detection and repair.

Nothing here blocks the loop: the wire-byte meter is read on a worker thread every
`METER_POLL_S`, so an `iteration` report is handled — and its fault applied — as it arrives.
A run whose members fall to half or fewer (every one still running has said it is `isolated`,
the rest are gone) ends at once as "lost majority", with the iterations it reached. When every
member is isolated but none is gone, their links may just have lapsed together (a stalled
router), and they heal once the others are back (agent/view_agreement.py): the verdict then waits
`LAPSE_GRACE_S` for a `healed` report, and a member that healed is no longer isolated.
"""

from __future__ import annotations

import asyncio
import time

from collections.abc import Callable

from dorl_runtime.agent.commands import RunCommand
from dorl_runtime.agent.view_agreement import HEAL_WAIT_S
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.fault_injector import FaultInjector
from dorl_runtime.swarm.observer import SwarmObserver, next_within
from dorl_runtime.swarm.report import RunReport
from dorl_runtime.swarm.wirebytes import LinkMeter, TcpMeter

log = get_logger("dorl.swarm")
RESEND_S = 1.0
# How long a run every member left as isolated, none of them gone, waits for one to heal: the
# agents' own wait for late reconnections, and a little for the report to travel.
LAPSE_GRACE_S = HEAL_WAIT_S + 2.0
METER_POLL_S = 0.5  # a socket that lives shorter than this between polls is not counted


class RunCollector:
    def __init__(self, observer: SwarmObserver, command: RunCommand, members: list[int],
                 faults: FaultInjector, meter: TcpMeter | LinkMeter | None, timeout_s: float) -> None:
        self.observer = observer
        self.command = command
        self.members = members
        self.faults = faults
        self.meter = meter
        self.timeout_s = timeout_s
        self.started: set[int] = set()
        self.done: dict[int, dict] = {}  # agent → its `done` report
        self.order: list[dict] = []  # the root's `iteration` reports, as they came
        self.root_members: list[int] | None = None  # the final view, from the root's `done`
        self.isolated: set[int] = set()  # members that stopped without a majority
        self.refused: dict[int, str] = {}  # members that refused the run command, and why
        self.start_views: dict[int, int] = {}  # agent → members in the view it started with
        self.stop_reason = ""
        self.alive: Callable[[], list[int]] | None = None  # processes alive now (local swarms)
        self.lapse_since: float | None = None  # since when every member is isolated, none gone

    async def collect(self, report: RunReport) -> None:
        """Run to completion or timeout; fills `report` (all but the wire bytes and the fault-free cost)."""
        if self.meter is not None:
            await asyncio.to_thread(self.meter.start)
        q = self.observer.listen()
        t0 = time.time()
        self.faults.arm()
        self._send()
        stop = asyncio.Event()
        poller = asyncio.create_task(self._poll_meter(stop)) if self.meter is not None else None
        try:
            report.completed = await self._gather(q)
        finally:
            self.observer.unlisten(q)
            self.faults.disarm()
            if poller is not None:  # let a poll in flight finish: the final read comes after it
                stop.set()
                await asyncio.gather(poller, return_exceptions=True)
        end_t = max((d["t"] for d in self.done.values()), default=time.time())
        report.wall_s = end_t - t0
        report.stop_reason = self.stop_reason
        report.iterations_reached = len({ev["iteration"] for ev in self.order})
        self.faults.settle(end_t, report.iterations_reached)
        self._landed_iterations()
        await self.faults.restore()
        self._assemble(report)

    async def _poll_meter(self, stop: asyncio.Event) -> None:
        """Read the kernel's counters on a worker thread (`ss` takes tens of ms), off the loop."""
        while True:
            try:
                async with asyncio.timeout(METER_POLL_S):
                    await stop.wait()
                return
            except TimeoutError:
                pass
            await asyncio.to_thread(self.meter.poll)

    def _landed_iterations(self) -> None:
        """Measure each fault's landing iteration from the root's own report times: the
        iteration in flight is one past the last one the root finished before the fault."""
        for rec in self.faults.records:
            if rec.applied_t is None:
                continue
            before = [ev["iteration"] for ev in self.order if ev["t"] <= rec.applied_t]
            rec.landed_iteration = max(before) + 1 if before else 0

    def _send(self) -> None:
        self.observer.ctl(self.command.to_map(), self.command.run)

    async def _gather(self, q) -> bool:
        """Handle the run's reports until every member is done (True) or the time is up (False)."""
        resend_at = time.monotonic() + RESEND_S
        deadline = time.monotonic() + self.timeout_s
        while True:
            if self.root_members is not None and set(self.root_members) <= set(self.done):
                self.stop_reason = "completed"
                return True
            if self._lost_majority():
                return False
            if self.refused and set(self.members) <= set(self.refused):
                self.stop_reason = (f"refused by every member: {', '.join(sorted(set(self.refused.values())))}")
                log.warning("run refused", run=self.command.run, agents=sorted(self.refused))
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                self.stop_reason = (f"timed out after {self.timeout_s:g} s with {len(self.done)} of "
                                    f"{len(self.members)} members done")
                log.warning("run timed out", run=self.command.run, done=len(self.done))
                return False
            if time.monotonic() > resend_at and not set(self.members) <= self.started | set(self.done):
                # A run command that did not reach every agent is sent again; bounded by the timeout.
                self._send()
                resend_at = time.monotonic() + RESEND_S
            ev = await next_within(q, min(left, 0.25))
            if ev is not None and ev.get("run") == self.command.run:
                self._on_event(ev)

    def _lost_majority(self) -> bool:
        """Every member still running said `isolated`, or half or more are gone (and, when none
        is gone, for `LAPSE_GRACE_S` with no one healed)."""
        if not self.isolated:  # the common case, checked on every report: no process listing
            self.lapse_since = None
            return False
        alive = set(self.alive()) if self.alive is not None else set(self.members)
        running = set(self.members) & alive
        if not running <= self.isolated | set(self.done):
            self.lapse_since = None
            return False
        if running == set(self.members):  # nobody gone: a lapse they may all heal from
            now = time.monotonic()
            if self.lapse_since is None:
                self.lapse_since = now
            if now - self.lapse_since < LAPSE_GRACE_S:
                return False
        left = len(running - self.isolated)
        self.stop_reason = (f"lost majority: {left} of {len(self.members)} members left "
                            f"(isolated {sorted(self.isolated)}, gone {sorted(set(self.members) - alive)})")
        log.warning("run lost its majority", run=self.command.run, isolated=sorted(self.isolated))
        return True

    def _on_event(self, ev: dict) -> None:
        kind = ev["ev"]
        if kind == "started":
            self.started.add(ev["agent"])
            if isinstance(ev.get("members"), int):
                self.start_views[ev["agent"]] = ev["members"]
        elif kind == "isolated":
            self.isolated.add(ev["agent"])
        elif kind == "healed":
            self.isolated.discard(ev["agent"])
        elif kind == "refused":
            self.refused[ev["agent"]] = f"{ev.get('reason')} ({str(ev.get('detail', ''))[:60]})"
        elif kind == "iteration":
            self.order.append(ev)
            self.faults.on_iteration(ev["iteration"])
            for rec in self.faults.records:
                if rec.epoch is not None and rec.repair_s is None and ev.get("epoch", 0) >= rec.epoch:
                    rec.repair_s = ev["t"] - rec.applied_t
        elif kind == "detect":
            gone = set(ev.get("gone") or [])
            for rec in self.faults.records:
                if rec.applied_t is not None and rec.detect_s is None and gone & set(rec.targets):
                    rec.detect_s = ev["t"] - rec.applied_t
                    rec.epoch = ev.get("epoch")
        elif kind == "resume":
            for rec in self.faults.records:
                if rec.epoch is not None and rec.resume_s is None and ev.get("epoch", 0) >= rec.epoch:
                    rec.resume_s = ev["t"] - rec.applied_t
        elif kind == "done":
            self.done[ev["agent"]] = ev
            if isinstance(ev.get("members"), list):
                self.root_members = [int(m) for m in ev["members"]]

    def _assemble(self, report: RunReport) -> None:
        done = self.done
        # The root's per-iteration reports, in the order they happened (after a repair an
        # iteration number can repeat: the resumed view redoes it).
        for ev in self.order:
            report.global_cost.append(ev["global_cost"])
            report.local_cost.append(ev["local_cost"])
            report.unfairness.append(ev["unfairness"])
            report.iteration_t.append(ev["t"])
            report.epochs.append(ev.get("epoch", 0))
        report.iterations_redone = len(self.order) - len({ev["iteration"] for ev in self.order})
        report.members = sorted(self.members)
        if self.root_members or done:
            report.survivors = sorted(self.root_members or done)
        else:  # no final view (lost majority, timeout): the members still running
            alive = set(self.alive()) if self.alive is not None else set()
            report.survivors = sorted(set(self.members) & alive)
        self._assemble_selections(report)
        report.messages_counted_agents = sorted(done)
        for a, d in sorted(done.items()):
            report.final[a] = d["plan"]
            m = d.get("meter", {})
            report.per_agent[a] = {"messages": m.get("messages", 0), "bytes": m.get("bytes", 0),
                                   "rejected": m.get("rejected", {}), "wall_s": d.get("wall_s")}
            report.messages += m.get("messages", 0)
            report.bytes += m.get("bytes", 0)
            for phase, (n, b) in m.get("by_phase", {}).items():
                row = report.messages_by_phase.setdefault(phase, [0, 0])
                row[0] += n
                row[1] += b
            for it, (n, b) in m.get("by_iteration", {}).items():
                row = report.messages_by_iteration.setdefault(int(it), [0, 0])
                row[0] += n
                row[1] += b
            for reason, n in m.get("rejected", {}).items():
                report.rejected[reason] = report.rejected.get(reason, 0) + n

    def _assemble_selections(self, report: RunReport) -> None:
        """Each iteration's plan of every starting member, in id order (`selected`, columns
        `selected_agents`): -1 for a member that never reported done, the previous plan where its
        report skips an iteration. `selected_by_agent` keys the same by agent id, with None
        (not known) where `selected` has -1: an agent that died took its selections with it."""
        last: dict[int, int] = {}
        its = sorted({int(k) for d in self.done.values() for k in d.get("selected", {})})
        members = sorted(self.members)
        by_agent: dict[int, list[int | None]] = {a: [] for a in members}
        for it in its:
            for a, d in self.done.items():
                plan = d.get("selected", {}).get(str(it))
                if plan is not None:
                    last[a] = plan
            report.selected.append([last.get(a, -1) for a in members])
            for a in members:
                by_agent[a].append(last.get(a))
        report.selected_by_agent = by_agent
