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
"""

from __future__ import annotations

import secrets
from dataclasses import replace

from dorl_runtime.agent.commands import RunCommand
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.epos.costs import needs_goal
from dorl_runtime.epos.dataset import read_dataset
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.swarm.children import Children
from dorl_runtime.swarm.collector import RunCollector
from dorl_runtime.swarm.fault_injector import FaultInjector
from dorl_runtime.swarm.netns import Topology
from dorl_runtime.swarm.observer import SwarmObserver
from dorl_runtime.swarm.processes import SwarmProcesses
from dorl_runtime.swarm.report import FaultRecord, RunReport
from dorl_runtime.swarm.spec import SwarmSpec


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
        self._reference_cost: float | None = None
        self._reference_done = False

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
            self.observer.open(self.processes.router_socket, self.creds, spec.lease_ms)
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
        await self.observer.close()
        await self.processes.close()

    async def wait_formed(self, agents: list[int], timeout: float) -> None:
        """Until every listed agent reports the same view: exactly these agents."""
        await self.observer.wait_formed(agents, timeout, self.processes.exited)

    def alive_agents(self) -> list[int]:
        return self.processes.alive_agents() if self.spec.local else list(self.spec.agents)

    # --- runs -----------------------------------------------------------------------------------

    async def run(self, run: int | None = None) -> RunReport:
        """One EPOS run over the agents alive now, with the fault plan's faults for this run."""
        spec = self.spec
        run = self.run_counter if run is None else run
        self.run_counter = run + 1
        members = self.alive_agents()
        # A restarted or unfrozen agent must be back in every view before the run starts.
        await self.wait_formed(members, spec.ready_timeout_s)
        report = RunReport(run)
        report.faults = [FaultRecord(f, []) for f in (spec.faults.for_run(run) if spec.faults else [])]
        faults = FaultInjector(self.processes, report.faults, members)
        meter = self.processes.wire_meter() if spec.local else None
        collector = RunCollector(self.observer, self._run_command(run, members), members, faults, meter,
                                 spec.run_timeout_s)
        await collector.collect(report)
        if report.faults and spec.dataset:
            report.fault_free_global_cost = self._fault_free_cost()
        if meter is not None:
            report.wire_bytes = meter.wire_bytes()
        return report

    def _run_command(self, run: int, members: list[int]) -> RunCommand:
        spec = self.spec
        kinds = [self.observer.sparse[a] for a in members if a in self.observer.sparse]
        return RunCommand(
            run, replace(spec.epos, timeout=spec.epos.timeout or spec.epos_timeout_s or None),
            mode=spec.mode, warm=spec.warm_repair,
            all_sparse=all(kinds) if len(kinds) == len(members) else None,
        )

    def _fault_free_cost(self) -> float | None:
        """The final global cost of the same run without faults (in-process cores, same seed)."""
        if not self._reference_done:
            problem = read_dataset(self.spec.dataset, max_plans=self.spec.max_plans, target=self.spec.target,
                                   need_target=needs_goal(self.spec.epos.global_cost)).problem()
            ref = run_cores(problem, replace(self.spec.epos, timeout=None))
            self._reference_cost = ref.global_cost[-1] if ref.global_cost else None
            self._reference_done = True
        return self._reference_cost


async def swarm_up(spec: SwarmSpec, runs: int) -> list[RunReport]:
    async with Swarm(spec) as swarm:
        return [await swarm.run(r) for r in range(runs)]
