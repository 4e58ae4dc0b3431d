"""Fault plans for a flying swarm (`dorl swarm fly --faults PLAN`): when a fault lands, on whom,
what it does, and what the report says of it.

The plan is swarm/faults.py's TOML, read with `flying=True`; `check_fly_plan` refuses, before
anything starts, a fault for an episode or a period the swarm will not fly:

    [[fault]]
    action = "kill"        # kill | freeze | unfreeze | restart | partition | heal | delay | loss | clear
    episode = 0            # which episode of --seeds (default 0)
    at_period = 1          # or at_s = 2.5
    agents = [2]           # drone ids, or random = n, or ["world"]
    duration_s = 1.0       # optional: undone that long after it landed

When. A fault is due at `at_period = t` when the first drone reports it has landed period t − 1
of the episode (the drones' `{"ev": "period", "episode", "t"}` reports; at_period 0: right after
the episode command), or at `at_s` seconds after the episode command went out. It is applied from
the event that makes it due, on the loop (signals at once, link changes on a worker thread: the
`FaultInjector` of `swarm up` does both), and recorded with when it landed: seconds into the
episode, the episode, and the period in flight (one above the highest period a drone has landed).

What, on a drone:
    kill       SIGKILL. The survivors repair the tree of the run in flight (view agreement) and
               start the next runs without it; the world stops waiting for it; it is missing from
               the period it did not fly on.
    freeze     SIGSTOP. Within its Zenoh lease nobody notices (the runs wait); past it, as killed.
    unfreeze   SIGCONT.
    restart    a new incarnation: the process is killed now if it runs, and started again as soon as
               it is reaped; the swarm takes it back at a period (agent/flight.py: the members'
               vote in the observation round, a welcome, the world's whereabouts). Greedy drones
               and training swarms take nobody back mid-episode: there the new incarnation starts
               when the episode ends, before the next one. `duration_s` on a kill is a restart
               that long after the kill.
    partition, heal, delay, loss, clear: on the drone's veth link (`--netns`), as in `swarm up`.
On "world" (kill and freeze need duration_s: without the world no period closes):
    restart    SIGKILL, and a new world at once on the same state file (`dorl world --state`): it
               resumes the episode where it was, and once its new incarnation is up the episode
               command goes out again (a world that has the episode sends the same start again,
               which the drones drop as stale; one that never got it starts it). The drones ask
               their sensing query again meanwhile.
    kill (its duration_s restarts it), freeze, unfreeze: signals on the world process.

On "learner" (a training swarm, `dorl swarm train --faults`; swarm/train.py's LearnerProcess):
    kill       SIGKILL; its duration_s starts a new incarnation on the same run folder
               (`dorl learner --resume-if-present`), which resumes from its checkpoint.
    restart    the same at once.
    freeze, unfreeze: signals. partition, heal, delay, loss, clear: on the learner's own veth
               link (with --netns the learner runs on its own namespace, like a drone).
    In sync mode a new incarnation starts when no episode is in flight (at once between
    episodes, else once the episode in flight ends, which the orchestrator waits for): an episode
    half flown before it subscribed would reach it with its first periods missing.

What stays. A fault holds until its duration_s or a later fault undoes it, across episodes too: a
drone frozen for good stays out of the later episodes, and the swarm's runs go on without it.

A drone that comes back mid-episode with its process intact — thawed or healed after its lease ran
out — is taken back the same way (the welcome makes it abandon the period it was still in).
"""

from __future__ import annotations

import asyncio
import signal
import time
from dataclasses import dataclass

from dorl_runtime.agent.world_protocol import WorldCommand
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.fault_injector import FaultInjector
from dorl_runtime.swarm.faults import LEARNER, UNDO, WORLD, Fault, FaultPlan, FaultPlanError
from dorl_runtime.swarm.observer import SwarmObserver
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.report import FaultRecord
from dorl_runtime.swarm.spec import SwarmError

log = get_logger("dorl.swarm")
RESTART_NOTE = "a drone joins at an episode start: its new incarnation started when the episode ended"
TAKE_BACK_NOTE = "its new incarnation started at once; the swarm takes it back at a period"
LOSES_THE_DRONE = {"kill": "killed", "freeze": "frozen", "partition": "partitioned", "restart": "restarted"}


def check_fly_plan(plan: FaultPlan, episodes: int, periods: int | None, source: str = "<plan>", *,
                   learner: bool = False) -> None:
    """Refuse a fault that would never land: an episode ≥ `episodes`, a period ≥ `periods` (None:
    not known here), one of a `swarm up` plan, or — unless `learner` (a training swarm) — one on
    the learner."""
    flies = "--episodes" if learner else "--seeds"
    for f in plan.faults:
        where = f"{source}: fault #{f.index + 1} ({f.action})"
        if not f.flying:
            raise FaultPlanError(f"{where}: is a `swarm up` fault (timed by run); read the plan with flying=True")
        if LEARNER in f.agents and not learner:
            raise FaultPlanError(f"{where}: a flying swarm has no learner; learner faults belong to "
                                 "`dorl swarm train --faults`")
        if f.episode >= episodes:
            raise FaultPlanError(f"{where} is for episode {f.episode}, but {flies} {episodes} flies episodes "
                                 f"0..{episodes - 1} (it would never be applied)")
        if f.at_period is not None and periods is not None and f.at_period >= periods:
            raise FaultPlanError(f"{where} is due at period {f.at_period}, but --periods {periods} makes periods "
                                 f"0..{periods - 1} (it would never be applied)")


@dataclass
class FlyFaultRecord(FaultRecord):
    """A fault of a flying swarm: `FaultRecord` plus where in the episodes it landed."""

    landed_episode: int | None = None
    landed_period: int | None = None  # the period in flight when it landed
    undone_episode: int | None = None  # the episode in flight when it was undone (None: between episodes)
    restarted_after_episode: int | None = None  # a drone's new incarnation started once this episode ended
    note: str | None = None

    def to_json(self) -> dict:
        f = self.fault
        landed = self.applied_t is not None
        return {
            "action": f.action, "targets": list(self.targets), "plan_index": f.index,
            "episode": f.episode, "at_period": f.at_period, "at_s": f.at_s, "duration_s": f.duration_s,
            "applied": landed, "skipped": self.skipped, "method": self.method,
            "landed_s": self.landed_s if landed else None,
            "landed_episode": self.landed_episode if landed else None,
            "landed_period": self.landed_period if landed else None,
            "undone": self.undone_t is not None, "undone_episode": self.undone_episode,
            "restarted_after_episode": self.restarted_after_episode,
            "reason": self.reason if self.reason is not None else self.skipped, "note": self.note,
        }


class WorldProcess:
    """The world service of a flying swarm as a process the orchestrator can restart: every
    incarnation runs on the same state file, so a new one resumes the episode."""

    def __init__(self, processes: SwarmProcesses, observer: SwarmObserver, args: list[str], state_path: str,
                 ready_timeout_s: float) -> None:
        self.processes, self.observer = processes, observer
        self.args, self.state_path = list(args), state_path
        self.ready_timeout_s = ready_timeout_s
        self.incarnation = 0
        self.command: WorldCommand | None = None  # the episode in flight: asked for again after a restart

    def spawn(self) -> None:
        # an explicit incarnation, so the orchestrator can wait for this one's token and not the last's
        self.incarnation = max(time.time_ns() // 1000, self.incarnation + 1)
        self.processes.spawn_world([*self.args, "--state", self.state_path, "--incarnation", str(self.incarnation)])

    def spawn_if_not_forked(self) -> None:
        """The router serves: a spawned world starts now; a forked one waits for the fork server to
        be ready (`spawn_if_absent` after `start_router`), rather than block the loop here."""
        if not self.processes.forks:
            self.spawn()

    def spawn_if_absent(self) -> None:
        if self.processes.world() is None:
            self.spawn()

    async def restart(self) -> None:
        """Kill the running world (if it runs), start a new one, and once it serves ask for the
        episode in flight again; SwarmError if it does not come up in time."""
        child = self.processes.world()
        if child is not None:
            if child.alive():
                child.signal(signal.SIGKILL)
            await asyncio.to_thread(child.proc.wait)  # reaping a process with Zenoh's threads takes ms
        self.spawn()
        await self.wait_up()
        if self.command is not None:
            self.observer.world_ctl(self.command)

    async def wait_up(self) -> None:
        key = self.observer.keys.world_alive(self.incarnation)
        deadline = time.monotonic() + self.ready_timeout_s

        def alive() -> bool:
            return any(r.ok is not None for r in self.observer.session.liveliness().get(key, timeout=1.0))

        while not await asyncio.to_thread(alive):
            if time.monotonic() > deadline:
                raise SwarmError(f"the restarted world service did not come up within {self.ready_timeout_s:.0f}s; "
                                 f"exited: {self.processes.exited()[:10]}")


class FlyFaultInjector(FaultInjector):
    """The faults of a flying swarm's plan, over all its episodes.

    Shares the signals, the link changes and their records with `swarm up`'s `FaultInjector`;
    times them by episode and period, acts on the world service too, and starts a restarted
    drone's new incarnation between episodes."""

    def __init__(self, processes: SwarmProcesses, plan: FaultPlan, world: WorldProcess, learner=None,
                 take_back: bool = False) -> None:
        """`learner`: a training swarm's learner process (swarm/train.py's LearnerProcess: child(),
        kill(), restart(), link_id, defer_restarts), the target "learner"; None in a flying swarm.
        `take_back`: the drones take a restarted drone back mid-episode (not greedy ones), so its
        new incarnation starts at once."""
        records = [FlyFaultRecord(f, []) for f in plan.faults]
        super().__init__(processes, records, list(processes.spec.agents))
        self.world = world
        self.learner = learner
        self._learner_restart: FaultRecord | None = None  # deferred to the episode's end (sync)
        self.episode: int | None = None  # the episode in flight; None between episodes
        self.period_in_flight = 0
        self._restarts: dict[int, FlyFaultRecord] = {}  # drones to start again once the episode ends
        self.take_back = take_back

    # --- the episodes ----------------------------------------------------------------------------

    def start_episode(self, episode: int, command: WorldCommand) -> None:
        """The episode command has just gone out: arm the episode's timed faults, apply at_period 0."""
        loop = asyncio.get_running_loop()
        self.episode, self.t0, self.period_in_flight = episode, time.time(), 0
        self.world.command = command
        for rec in self._of(episode):
            if rec.fault.at_s is not None:
                self._pending.append(loop.call_later(rec.fault.at_s, self._fire, rec))
        self._due(0)

    def on_period(self, episode: int, t: int) -> None:
        """A drone reported it has landed period t of `episode`."""
        if episode != self.episode:
            return
        self.period_in_flight = max(self.period_in_flight, t + 1)
        self._due(t + 1)

    async def end_episode(self, episode: int) -> None:
        """The episode's report is in: its faults not reached never will be; what it deferred (a
        drone's new incarnation) happens now, before the next episode."""
        for h in self._pending:
            h.cancel()
        self._pending.clear()
        took = time.time() - (self.t0 or time.time())
        for rec in self._of(episode):
            if rec.applied_t is None and rec.skipped is None:
                f = rec.fault
                rec.targets = rec.targets or [a for a in f.agents if a != "root"]
                rec.reason = (f"not reached: the episode ended after period {self.period_in_flight - 1}, before "
                              f"period {f.at_period}" if f.at_period is not None else
                              f"not reached: the episode ended {took:.3f} s in, before {f.at_s} s")
            elif rec.skipped is not None:
                rec.reason = rec.skipped
        self.episode = None
        self.world.command = None
        await self._drain()  # kills reaped, link changes made, a world restart done
        for drone, rec in sorted(self._restarts.items()):
            self._spawn(drone)
            rec.restarted_after_episode = episode
        self._restarts.clear()
        if self._learner_restart is not None:  # before the next episode: the orchestrator waits for it
            rec, self._learner_restart = self._learner_restart, None
            await self._restart_learner(rec)

    async def close(self) -> None:
        """The swarm is stopping: nothing more lands, nothing is undone."""
        self.disarm()
        for h in self._undo:
            h.cancel()
        await self._drain()

    def _of(self, episode: int) -> list[FlyFaultRecord]:
        return [r for r in self.records if r.fault.episode == episode]

    def _due(self, period: int) -> None:
        for rec in self._of(self.episode):
            if rec.fault.at_period is not None and rec.fault.at_period <= period:
                self._fire(rec)

    # --- who is out, and why -----------------------------------------------------------------------

    def held_out(self, episode: int, drone: int) -> str | None:
        """Why the faults keep `drone` from flying `episode`: a kill, freeze, partition or restart
        that landed on it in this episode, or one from before that still holds; None if none."""
        pending = self._restarts.get(drone)
        if pending is not None:
            return f"{self._what(pending)}; its new incarnation starts when episode {episode} ends"
        struck = [r for r in self.records if r.applied_t is not None and drone in r.targets
                  and r.fault.action in LOSES_THE_DRONE]
        for rec in sorted(struck, key=lambda r: r.applied_t, reverse=True):
            if rec.landed_episode == episode:
                if rec.undone_t is None or (rec.fault.action == "restart" and not self.take_back):
                    return self._what(rec)
                return self._what(rec) + ("; undone since: the swarm takes it back at a period" if self.take_back
                                          else "; undone since, it flies again from an episode start")
            if rec.undone_t is None and rec.fault.action != "restart":
                return self._what(rec)
        return None

    @staticmethod
    def _what(rec: FlyFaultRecord) -> str:
        return (f"{LOSES_THE_DRONE[rec.fault.action]} by fault #{rec.fault.index + 1} "
                f"(episode {rec.landed_episode}, period {rec.landed_period})")

    # --- landing and undoing --------------------------------------------------------------------

    def _fire(self, rec: FlyFaultRecord) -> None:
        if self.ended or self.episode != rec.fault.episode or rec.applied_t is not None or rec.skipped is not None:
            return
        self._apply(rec, self.members)
        if rec.applied_t is None:
            return
        rec.landed_s = rec.applied_t - (self.t0 or rec.applied_t)
        rec.landed_episode, rec.landed_period = self.episode, self.period_in_flight
        self._ends_earlier(rec)
        if rec.fault.duration_s is not None:
            self._undo.append(asyncio.get_running_loop().call_later(rec.fault.duration_s, self._undo_fault, rec))

    def _ends_earlier(self, rec: FlyFaultRecord) -> None:
        """An unfreeze, heal, clear or restart that lands undoes the earlier faults it answers on
        the same drones (a freeze, a partition, a delay or loss, a kill)."""
        for r in self.records:
            if (r is not rec and r.applied_t is not None and r.undone_t is None
                    and UNDO.get(r.fault.action) == rec.fault.action and set(r.targets) & set(rec.targets)):
                r.undone_t, r.undone_episode = rec.applied_t, self.episode

    def partitioned(self, drone: int) -> bool:
        """Whether a partition that holds cuts the drone off (its process runs; nobody sees it)."""
        return any(r.fault.action == "partition" and r.applied_t is not None and r.undone_t is None
                   and drone in r.targets for r in self.records)

    def _undo_fault(self, rec: FlyFaultRecord) -> None:
        action = UNDO.get(rec.fault.action)
        if action is None or rec.undone_t is not None or self.ended:
            return
        sub = FaultRecord(Fault(action, 0, 0.0, None, tuple(rec.targets), index=rec.fault.index,
                                episode=self.episode if self.episode is not None else rec.fault.episode), [])
        self._apply(sub, rec.targets)
        for drone, owner in self._restarts.items():
            if owner is sub:  # a kill's restart, deferred to the episode's end: it belongs to the kill
                self._restarts[drone] = rec
                rec.note = RESTART_NOTE
        if getattr(sub, "note", None) == TAKE_BACK_NOTE:  # a kill's restart at once: noted on the kill
            rec.note = TAKE_BACK_NOTE
        if self._learner_restart is sub:  # the learner's, likewise
            self._learner_restart = rec
            rec.note = "the new learner incarnation starts once the episode in flight ends"
        rec.undone_t = sub.applied_t if sub.applied_t is not None else time.time()
        rec.undone_episode = self.episode
        if sub.skipped is not None:
            rec.note = f"undo ({action}) failed: {sub.skipped}"

    def _targets(self, fault: Fault, members: list[int]) -> list[int | str]:
        out: list[int | str] = []
        for a in fault.agents:
            if a == WORLD:
                out.append(WORLD)
            elif a == LEARNER:
                if self.learner is None:
                    raise RuntimeError("this swarm has no learner")
                out.append(LEARNER)
            elif a == "root":  # the highest live id is the root of every tree the drones build
                alive = [m for m in self.processes.alive_agents() if m not in self._killed]
                if not alive:
                    raise RuntimeError("no live drone to be the root")
                out.append(max(alive))
            else:
                out.append(int(a))
        return out

    def _act(self, rec: FaultRecord, target: int | str) -> None:
        action = rec.fault.action
        if target == WORLD:
            self._act_on_world(rec, action)
        elif target == LEARNER:
            self._act_on_learner(rec, action)
        elif action == "restart":
            self._restart_drone(rec, int(target))
        else:
            super()._act(rec, target)

    def _restart_drone(self, rec: FaultRecord, drone: int) -> None:
        child = self.processes.agent(drone)
        if child is not None and child.alive():
            child.signal(signal.SIGKILL)
            self._killed.add(drone)
            self._track(asyncio.get_running_loop().create_task(asyncio.to_thread(child.proc.wait)))
        if self.episode is not None and not self.take_back:
            self._restarts[drone] = rec  # started in end_episode, once the kill is reaped
            if isinstance(rec, FlyFaultRecord):
                rec.note = RESTART_NOTE
            return
        if self.episode is not None:
            rec.note = TAKE_BACK_NOTE
        self._track(asyncio.get_running_loop().create_task(self._start_when_reaped(drone, child)))

    async def _start_when_reaped(self, drone: int, child) -> None:
        if child is not None:
            await asyncio.to_thread(child.proc.wait)
        self._spawn(drone)

    def _spawn(self, drone: int) -> None:
        self.processes.spawn_agent(drone)  # on the loop's (main) thread: PR_SET_PDEATHSIG follows it
        self._killed.discard(drone)

    def _act_on_world(self, rec: FaultRecord, action: str) -> None:
        child = self.processes.world()
        if action == "restart":
            self._track(asyncio.get_running_loop().create_task(self._restart_world(rec)))
        elif child is None:
            raise RuntimeError("the world service is not running")
        elif action == "kill":
            child.signal(signal.SIGKILL)
            self._track(asyncio.get_running_loop().create_task(asyncio.to_thread(child.proc.wait)))
        elif action == "freeze":
            child.freeze()
        elif action == "unfreeze":
            child.unfreeze()

    def _act_on_link(self, rec: FaultRecord, agent, topo) -> None:
        super()._act_on_link(rec, self.learner.link_id if agent == LEARNER else agent, topo)

    def _act_on_learner(self, rec: FaultRecord, action: str) -> None:
        child = self.learner.child()
        if action == "restart":
            if child is not None and child.alive():
                self._track(asyncio.get_running_loop().create_task(self.learner.kill()))
            if self.learner.defer_restarts and self.episode is not None:
                self._learner_restart = rec
                if isinstance(rec, FlyFaultRecord):
                    rec.note = "the new learner incarnation starts once the episode in flight ends"
                return
            self._track(asyncio.get_running_loop().create_task(self._restart_learner(rec)))
        elif child is None or not child.alive():
            raise RuntimeError("the learner service is not running")
        elif action == "kill":
            self._track(asyncio.get_running_loop().create_task(self.learner.kill()))
        elif action == "freeze":
            child.freeze()
        elif action == "unfreeze":
            child.unfreeze()

    async def _restart_learner(self, rec: FaultRecord) -> None:
        try:
            await self.learner.restart()
        except SwarmError as err:  # the run then times out waiting for the learner, naming it
            if rec.fault.action == "restart":
                rec.skipped = str(err)
            else:
                rec.note = f"its restart failed: {err}"
            log.warning("learner restart failed", reason=str(err))

    async def _restart_world(self, rec: FaultRecord) -> None:
        try:
            await self.world.restart()
        except SwarmError as err:
            rec.skipped = str(err)
            log.warning("world restart failed", reason=str(err))
