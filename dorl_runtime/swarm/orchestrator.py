"""`dorl swarm up`: a router and N agent processes on this machine, R runs, faults, measurements.

The orchestrator starts processes, triggers runs and listens; it never assigns tree positions
and never carries EPOS traffic. It watches the swarm through its own Zenoh session, connected
to the router over a Unix socket so that its traffic stays off the TCP links whose bytes are
measured (and crosses network namespaces when agents live on their own).

    async with Swarm(spec) as swarm:      # router + agents up, every agent sees all N
        report = await swarm.run(0)       # one EPOS run, faults of the plan applied
    # everything stopped: agents, router, namespaces, session — on errors and Ctrl-C too

Every wait has a bound (`ready_timeout_s`, `run_timeout_s`); a run that does not finish in time
is reported as incomplete, never waited on forever. The parts: `processes` (router, agents,
namespaces), `observer` (the orchestrator's session), `collector` (one run's reports),
`fault_injector` (one run's faults).

Nothing that blocks runs on the loop (the loop also serves the delay relays): the fault-free
reference cost runs in a worker process while the run goes on, the wire-byte counters are read
on worker threads.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import sys
from dataclasses import replace

from dorl_runtime.agent.commands import RunCommand
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.roles import ORCHESTRATOR
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.epos.costs import needs_goal
from dorl_runtime.epos.dataset import read_dataset
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.problem import EposConfig, EposProblem
from dorl_runtime.swarm.children import Children
from dorl_runtime.swarm.collector import RunCollector
from dorl_runtime.swarm.fault_injector import FaultInjector
from dorl_runtime.swarm.netns import Topology
from dorl_runtime.swarm.observer import SwarmObserver
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.report import FaultRecord, RunReport
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec


class Swarm:
    """Router + agents of one swarm on this machine (or an observer of one elsewhere); an async
    context manager."""

    def __init__(self, spec: SwarmSpec) -> None:
        self.spec = spec
        self.keys = Keys(spec.swarm)
        self.creds = spec.credentials or Credentials("dorl", secrets.token_urlsafe(18))
        self.processes = SwarmProcesses(spec, self.creds)
        self.observer = SwarmObserver(self.keys)
        self.run_counter = 0
        self._references: dict[str, asyncio.Task] = {}  # (agents, configuration) → fault-free cost

    # what tests and benchmarks look at
    @property
    def children(self) -> Children:
        return self.processes.children

    @property
    def topology(self) -> Topology | None:
        return self.processes.topology

    @property
    def port(self) -> int:
        return self.processes.port

    @property
    def socket_path(self) -> str:
        return self.processes.socket_path

    # --- bring-up and shutdown ------------------------------------------------------------------

    async def __aenter__(self) -> Swarm:
        try:
            await self._start()
        except BaseException:
            await self._stop()
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        await self._stop()

    async def _start(self) -> None:
        spec = self.spec
        if spec.local:
            await self.processes.start_router()
            self.observer.open(self.processes.router_socket, self.processes.credentials_for(ORCHESTRATOR), spec.lease_ms)
            self.processes.spawn_agents()
        else:  # join a running swarm as an observer
            self.observer.open(spec.connect, spec.credentials, spec.lease_ms)
        await self.wait_formed(spec.agents, spec.ready_timeout_s)

    async def _stop(self) -> None:
        if self.observer.session is not None and self.spec.local:
            try:
                self.observer.ctl({"cmd": "stop"})
            except Exception:
                pass
        # Stop the children first: the session's close would otherwise wait on their links.
        self.processes.stop_children()
        for task in self._references.values():
            task.cancel()  # kills its worker process
        await asyncio.gather(*self._references.values(), return_exceptions=True)
        await self.observer.close()
        await self.processes.close()

    async def wait_formed(self, agents: list[int], timeout: float, fresh: bool = False) -> None:
        """Until every listed agent reports the same view: exactly these agents (`fresh`: in a
        report sent after this call began, not one remembered from before)."""
        await self.observer.wait_formed(agents, timeout, self.processes.exited, fresh=fresh)

    async def next_free_run(self) -> int:
        """A run number above every run the agents have seen: on a swarm that already ran (an
        earlier `dorl swarm run`) numbering from 0 again would have every agent refuse the run
        command as stale. Asks every agent for its last run; never below this swarm's counter."""
        seen = await self.observer.ask_runs(self.spec.agents, self.spec.ready_timeout_s)
        return max([self.run_counter - 1, *(r for r, _ in seen.values())]) + 1

    def alive_agents(self) -> list[int]:
        return self.processes.alive_agents() if self.spec.local else list(self.spec.agents)

    # --- runs -----------------------------------------------------------------------------------

    async def run(self, run: int | None = None) -> RunReport:
        """One EPOS run over the agents alive now, with the fault plan's faults for this run."""
        spec = self.spec
        run = self.run_counter if run is None else run
        self.run_counter = run + 1
        members = self.alive_agents()
        # A restarted or unfrozen agent must be back in every view before the run starts, and
        # the view must be fresh: one remembered from before may hide a link that has lapsed.
        await self.wait_formed(members, spec.ready_timeout_s, fresh=True)
        rejected_before = {a: n for a, (_, n) in self.observer.runs.items()}
        report = RunReport(run)
        report.missing_at_start = self._missing(members)
        report.faults = [FaultRecord(f, []) for f in (spec.faults.for_run(run) if spec.faults else [])]
        reference = self._fault_free(members) if report.faults and spec.dataset else None
        faults = FaultInjector(self.processes, report.faults, members)
        meter = self.processes.wire_meter() if spec.local else None
        collector = RunCollector(self.observer, self._run_command(run, members), members, faults, meter,
                                 spec.run_timeout_s)
        if spec.local:
            collector.alive = self.processes.alive_agents
        await collector.collect(report)
        if not report.completed:
            await self._refused(report, members, collector.started | set(collector.done), rejected_before)
        for a, n in collector.start_views.items():
            if n != len(members):
                report.missing_at_start.setdefault(a, f"started with a view of {n} of {len(members)} members")
        if reference is not None:
            report.fault_free_agents = sorted(members)
            report.fault_free_global_cost = await reference
            if report.completed and report.survivors and sorted(report.survivors) != sorted(members):
                report.fault_free_survivors_global_cost = await self._fault_free(report.survivors)
        if meter is not None:
            report.wire_bytes = await asyncio.to_thread(meter.wire_bytes)
        return report

    async def _refused(self, report: RunReport, members: list[int], started: set[int],
                       rejected_before: dict[int, int]) -> None:
        """Members that never started the run: those whose last run is this one or later refused
        the run command as stale (the agents' rule: a run command must be above every run they
        have seen). Said in the report — `rejected` counts what they rejected during the run —
        instead of a bare time-out."""
        alive = set(self.alive_agents())  # a dead or frozen member cannot answer: not asked
        silent = [a for a in members if a not in started and a in alive]
        if not silent:
            return
        seen = await self.observer.ask_runs(silent, min(5.0, self.spec.ready_timeout_s))
        stale = {a: seen[a] for a in silent if a in seen and seen[a][0] >= report.run}
        if not stale:
            return
        n = sum(max(1, count - rejected_before.get(a, 0)) for a, (_, count) in stale.items())
        report.rejected["stale-run"] = report.rejected.get("stale-run", 0) + n
        last = sorted({r for r, _ in stale.values()})
        report.stop_reason += (f"; agents {sorted(stale)} refused run command {report.run} as stale-run "
                               f"(their last run: {', '.join(map(str, last))}; {n} rejected)")

    def _missing(self, members: list[int]) -> dict[int, str]:
        """The swarm's agents that do not start this run, and why."""
        out = {}
        for a in self.spec.agents:
            if a in members:
                continue
            child = self.processes.agent(a) if self.spec.local else None
            if child is None:
                out[a] = "not started"
            elif child.frozen:
                out[a] = "frozen"
            else:
                out[a] = f"process exited ({child.proc.poll()})"
        return out

    def _run_command(self, run: int, members: list[int]) -> RunCommand:
        spec = self.spec
        kinds = [self.observer.sparse[a] for a in members if a in self.observer.sparse]
        return RunCommand(
            run, replace(spec.epos, timeout=spec.epos.timeout or spec.epos_timeout_s or None),
            mode=spec.mode, warm=spec.warm_repair,
            all_sparse=all(kinds) if len(kinds) == len(members) else None,
        )

    def _fault_free(self, agents: list[int]) -> asyncio.Task:
        """The final global cost of the same run over `agents` without faults (in-process cores,
        same seed), computed in a worker process — seconds of CPU that must not stall the loop
        (a thread would, through the GIL). Started as the run starts; awaited after it."""
        spec = self.spec
        args = (str(spec.dataset), spec.max_plans, None if spec.target is None else str(spec.target),
                replace(spec.epos, timeout=None), tuple(sorted(agents)))
        key = repr(args)  # the same agents under another configuration is another reference
        task = self._references.get(key)
        if task is None:
            task = asyncio.get_running_loop().create_task(_in_worker(args))
            self._references[key] = task
        return task


async def _in_worker(args: tuple) -> float | None:
    """`fault_free_cost(*args)` in a fresh interpreter (not fork: this process runs Zenoh's
    threads; not multiprocessing's spawn: that re-runs the caller's unguarded `__main__`).
    Arguments and result travel as JSON; the EPOS options in the run command's own encoding."""
    dataset, max_plans, target, config, agents = args
    request = {"dataset": dataset, "max_plans": max_plans, "target": target, "agents": list(agents),
               "command": RunCommand(0, config).to_map()}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", "from dorl_runtime.swarm.orchestrator import fault_free_main; fault_free_main()",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        out, err = await proc.communicate(json.dumps(request).encode())
    except asyncio.CancelledError:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        raise
    if proc.returncode != 0:
        raise SwarmError(f"fault-free reference failed (exit {proc.returncode}): {err.decode()[-500:]}")
    return json.loads(out)


def fault_free_main() -> None:
    """The worker process: the request as JSON on stdin, the cost (or null) as JSON on stdout."""
    req = json.loads(sys.stdin.buffer.read())
    config = RunCommand.from_map(req["command"]).epos
    cost = fault_free_cost(req["dataset"], req["max_plans"], req["target"], config, tuple(req["agents"]))
    sys.stdout.write(json.dumps(cost))


def fault_free_cost(dataset: str, max_plans: int | None, target: str | None, config: EposConfig,
                    agents: tuple[int, ...]) -> float | None:
    """The final global cost of EPOS over these agents of the dataset, no faults (worker process)."""
    data = read_dataset(dataset, max_plans=max_plans, target=target, need_target=needs_goal(config.global_cost))
    full = data.problem()
    keep = [i for i, a in enumerate(full.ids) if a in set(agents)]
    problem = EposProblem(plans=tuple(full.plans[i] for i in keep), goal=full.goal,
                          ids=tuple(full.ids[i] for i in keep))
    ref = run_cores(problem, config)
    return ref.global_cost[-1] if ref.global_cost else None


async def swarm_up(spec: SwarmSpec, runs: int) -> list[RunReport]:
    async with Swarm(spec) as swarm:
        if spec.local:  # agents started just now: runs 0..R-1, the numbers fault plans name
            return [await swarm.run(r) for r in range(runs)]
        # a swarm that already runs (`dorl swarm run`): number on from the last run its agents saw
        swarm.run_counter = await swarm.next_free_run()
        return [await swarm.run() for _ in range(runs)]
