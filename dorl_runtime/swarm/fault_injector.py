"""Applying one run's faults when they are due, and undoing them.

Kill, freeze, unfreeze and restart act on agent processes (signals, a new process); partition,
heal, delay, loss and clear act on an agent's veth link (`netns.Topology`) or, for delay on a
kernel without netem, on its delay relay. A fault is due at `at_s` after the run command went
out, or when the root reports the iteration before `at_iteration`; one with `duration_s` is
undone that long after it was applied. A fault that cannot be applied is recorded as skipped,
never fatal. When the run ends, whatever is still in force is undone, so the next run starts
from a whole swarm.

A fault is applied from the event that makes it due, on the loop, without waiting on anything:
signals and process starts act at once; link changes (`ip`, `tc`) run on a worker thread, the
fault's landing time taken as they start. Each record says when it landed (`landed_s`, and the
root's iteration in flight, `landed_iteration`) beside when it was planned; a fault the run never
reached is reported with `applied: false` and the reason.
"""

from __future__ import annotations

import asyncio
import signal
import time

from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.faults import NETWORK_ACTIONS, UNDO, Fault
from dorl_runtime.swarm.netns import Topology
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.report import FaultRecord

log = get_logger("dorl.swarm")
UNDONE_AT_RUN_END = ("freeze", "partition", "delay", "loss")


class FaultInjector:
    """The faults of one run, over the agents that started it."""

    def __init__(self, processes: SwarmProcesses, records: list[FaultRecord], members: list[int]) -> None:
        self.processes = processes
        self.records = records
        self.members = members
        self._pending: list[asyncio.TimerHandle] = []  # faults due at a time
        self._undo: list[asyncio.TimerHandle] = []  # faults with a duration, applied
        self._tasks: set[asyncio.Task] = set()  # link changes on worker threads
        self.t0: float | None = None  # when the run command went out (time.time)
        self.iteration_in_flight = 0  # the root's last reported iteration + 1
        self.ended = False
        self._killed: set[int] = set()  # signalled in this run (perhaps not reaped yet)

    def arm(self) -> None:
        """Schedule the faults due at a time; call as the run command goes out."""
        loop = asyncio.get_running_loop()
        self.t0 = time.time()
        for rec in self.records:
            if rec.fault.at_s is not None:
                self._pending.append(loop.call_later(rec.fault.at_s, self._fire, rec))

    def on_iteration(self, iteration: int) -> None:
        """The root reported `iteration`: apply the faults due at the next one."""
        self.iteration_in_flight = max(self.iteration_in_flight, iteration + 1)
        for rec in self.records:
            if rec.fault.at_iteration is not None and rec.applied_t is None and rec.skipped is None \
                    and iteration + 1 >= rec.fault.at_iteration:
                self._fire(rec)

    def disarm(self) -> None:
        """The run is over: faults not yet due never will be."""
        self.ended = True
        for h in self._pending:
            h.cancel()

    def settle(self, end_t: float, iterations_reached: int) -> None:
        """After the run: say of every fault whether it landed in the run, and why not."""
        for rec in self.records:
            f = rec.fault
            if rec.skipped is not None:
                rec.reason = rec.skipped
            elif rec.applied_t is None:
                if not rec.targets:  # the planned victims ("root" is only known when it lands)
                    rec.targets = [a for a in f.agents if isinstance(a, int)]
                if f.at_iteration is not None:
                    rec.reason = (f"not reached: the run ended after {iterations_reached} iterations, "
                                  f"before iteration {f.at_iteration}")
                else:
                    rec.reason = f"not reached: the run ended {end_t - (self.t0 or end_t):.3f} s in, before {f.at_s} s"
            else:
                rec.in_run = rec.applied_t <= end_t
                if not rec.in_run:
                    rec.reason = f"landed {rec.applied_t - end_t:.3f} s after the run ended"

    async def restore(self) -> None:
        """Undo what is still in force, so the next run starts from a whole swarm."""
        for h in self._undo:
            h.cancel()
        await self._drain()
        for rec in self.records:
            if rec.applied_t is not None and rec.undone_t is None and rec.fault.action in UNDONE_AT_RUN_END:
                self._undo_fault(rec)
        await self._drain()

    async def _drain(self) -> None:
        while self._tasks:
            await asyncio.gather(*list(self._tasks), return_exceptions=True)

    def _fire(self, rec: FaultRecord) -> None:
        if self.ended or rec.applied_t is not None or rec.skipped is not None:
            return
        self._apply(rec, self.members)
        if rec.applied_t is not None:
            rec.landed_s = rec.applied_t - (self.t0 or rec.applied_t)
            rec.landed_iteration = self.iteration_in_flight
        if rec.fault.duration_s is not None and rec.applied_t is not None:
            loop = asyncio.get_running_loop()
            self._undo.append(loop.call_later(rec.fault.duration_s, self._undo_fault, rec))

    def _undo_fault(self, rec: FaultRecord) -> None:
        action = UNDO.get(rec.fault.action)
        if action is None or rec.undone_t is not None:
            return
        undo = Fault(action, rec.fault.run, 0.0, None, tuple(rec.targets), index=rec.fault.index)
        sub = FaultRecord(undo, [])
        self._apply(sub, rec.targets)
        rec.undone_t = sub.applied_t if sub.applied_t is not None else time.time()

    def _targets(self, fault: Fault, members: list[int]) -> list[int]:
        out = []
        for a in fault.agents:
            if a == "root":
                alive = [m for m in members if m in self.processes.alive_agents() and m not in self._killed]
                out.append(max(alive))  # the tree's position 0 is the highest id
            else:
                out.append(int(a))
        return out

    def _apply(self, rec: FaultRecord, members: list[int]) -> None:
        f = rec.fault
        t0 = time.time()  # before acting: a killed agent's socket closes, and is noticed, at once
        try:
            rec.targets = self._targets(f, members)
            if f.action in NETWORK_ACTIONS:
                topo = self._topology(f.action)
                rec.applied_t = t0  # taken as the change starts; a failure below clears it
                self._track(asyncio.get_running_loop().create_task(self._apply_on_link(rec, topo)))
                return
            for a in rec.targets:
                self._act(rec, a)
        except Exception as err:  # a fault that cannot be applied is reported, not fatal
            rec.skipped = str(err)
            log.warning("fault not applied", fault=f.describe(), reason=str(err))
            return
        rec.applied_t = t0
        log.info("fault applied", fault=f.describe(), agents=rec.targets)

    def _track(self, task: asyncio.Task) -> None:
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _apply_on_link(self, rec: FaultRecord, topo: Topology) -> None:
        """`ip`/`tc` calls block for milliseconds each: on a worker thread, never on the loop."""
        f = rec.fault
        try:
            for a in rec.targets:
                await asyncio.to_thread(self._act_on_link, rec, a, topo)
        except Exception as err:
            rec.applied_t = None
            rec.landed_s = rec.landed_iteration = None
            rec.skipped = str(err)
            log.warning("fault not applied", fault=f.describe(), reason=str(err))
            return
        log.info("fault applied", fault=f.describe(), agents=rec.targets)

    def _act(self, rec: FaultRecord, agent: int) -> None:
        f = rec.fault
        child = self.processes.agent(agent)
        if f.action == "kill":
            if child is not None:
                # SIGKILL lands at once; reaping a process with Zenoh's threads takes up to
                # hundreds of ms, so that waits on a worker thread.
                child.signal(signal.SIGKILL)
                self._killed.add(agent)
                self._track(asyncio.get_running_loop().create_task(asyncio.to_thread(child.proc.wait)))
        elif f.action == "freeze":
            if child is not None:
                child.freeze()
        elif f.action == "unfreeze":
            if child is not None:
                child.unfreeze()
        elif f.action == "restart":
            if child is not None and agent in self._killed:
                child.proc.wait(timeout=5)  # signalled already: reaped by now, or within ms
            if child is None or not child.alive():
                self.processes.spawn_agent(agent)

    def _act_on_link(self, rec: FaultRecord, agent: int, topo: Topology) -> None:
        f = rec.fault
        relay = self.processes.relays.get(agent)
        if f.action == "partition":
            topo.partition(agent)
            rec.method = "link-down"
        elif f.action == "heal":
            topo.heal(agent)
            rec.method = "link-up"
        elif f.action == "delay":
            if relay is not None:
                relay.set_delay(f.delay_ms)
                rec.method = "relay"
            else:
                rec.method = topo.shape(agent, delay_ms=f.delay_ms)
        elif f.action == "loss":
            rec.method = topo.shape(agent, loss_pct=f.loss_pct)
        elif f.action == "clear":
            if relay is not None:
                relay.set_delay(0.0)
            topo.unshape(agent)

    def _topology(self, action: str) -> Topology:
        if self.processes.topology is None:
            raise RuntimeError(f"{action} needs agents on network namespaces (--netns)")
        return self.processes.topology
