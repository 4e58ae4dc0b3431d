"""`dorl swarm up`: a router and N agent processes on this machine, R runs, faults, measurements.

The orchestrator starts processes, triggers runs and listens; it never assigns tree positions
and never carries EPOS traffic. It watches the swarm through its own Zenoh session, connected
to the router over a Unix socket so that its traffic stays off the TCP links whose bytes are
measured (and crosses network namespaces when agents live on their own).

    async with Swarm(spec) as swarm:      # router + agents up, every agent sees all N
        report = await swarm.run(0)       # one EPOS run, faults of the plan applied
    # everything stopped: agents, router, namespaces, session — on errors and Ctrl-C too

Every wait has a bound (`ready_timeout_s`, `run_timeout_s`); a run that does not finish in time
is reported as incomplete, never waited on forever.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field

from dorl_runtime.agent.envelope import Envelope, Kind, Rejected, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import digest
from dorl_runtime.agent.runtime import CTL_SENDER
from dorl_runtime.agent.zconf import Credentials, ZenohOptions, open_session
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.logs import get_logger
from dorl_runtime.swarm.faults import Fault, FaultPlan
from dorl_runtime.swarm.procs import Child, Children, dorl_command
from dorl_runtime.swarm.report import FaultRecord, RunReport
from dorl_runtime.swarm.wirebytes import TcpMeter

log = get_logger("dorl.swarm")
RELAY_PORT = 7448  # delay relays listen here, on each agent's router-side veth address


class SwarmError(RuntimeError):
    """The swarm could not be brought up (router or agents did not start in time)."""


def free_port(host: str = "127.0.0.1") -> int:
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class SwarmSpec:
    dataset: str
    agents: list[int]
    epos: EposConfig
    max_plans: int | None = None
    target: str | None = None  # the goal file, when the dataset folder has several
    faults: FaultPlan | None = None
    netns: bool = False
    mode: str = "tree"  # or "all-to-all"
    lease_ms: int = 1000
    epos_timeout_s: float = 1.0
    ready_timeout_s: float = 60.0
    run_timeout_s: float = 120.0
    log_dir: str | None = None
    swarm: str = field(default_factory=lambda: f"s{secrets.token_hex(4)}")
    # Set both to drive a swarm that already runs elsewhere (`dorl swarm run`): no processes
    # are started, faults and wire-byte counters are not available.
    connect: str | None = None
    credentials: Credentials | None = None
    warm_repair: bool = True  # survivors keep their selections across a repair (else re-select)


async def _get(q: asyncio.Queue, timeout: float):
    """The next item, or None after `timeout`. Not `wait_for`: on 3.11 it can swallow a
    cancellation (Ctrl-C) that arrives as the item does, and reports arrive all the time."""
    try:
        async with asyncio.timeout(timeout):
            return await q.get()
    except TimeoutError:
        return None


class Swarm:
    """Router + agents of one swarm on this machine; an async context manager."""

    def __init__(self, spec: SwarmSpec) -> None:
        self.spec = spec
        self.keys = Keys(spec.swarm)
        self.creds = spec.credentials or Credentials("dorl", secrets.token_urlsafe(18))
        self._tmp = tempfile.mkdtemp(prefix=f"dorl-{spec.swarm}-")
        self.children = Children(log_dir=spec.log_dir or self._tmp)
        self.topology = None
        self.port = 0
        self.socket_path = os.path.join(self._tmp, "router.sock")
        self.session = None
        self._subs: list = []
        self._queue: asyncio.Queue = asyncio.Queue()
        self.views: dict[int, tuple[int, str]] = {}  # agent → (members, digest) as last reported
        self.sparse: dict[int, bool] = {}  # agent → whether its plans are sparse (cost model)
        self._listeners: list[asyncio.Queue] = []
        self._pump: asyncio.Task | None = None
        self.run_counter = 0
        self.relays: dict = {}  # agent → DelayRelay, where delay faults need one (no netem)

    # --- bring-up -------------------------------------------------------------------------------

    async def __aenter__(self) -> "Swarm":
        try:
            await self._start()
        except BaseException:
            await self._stop()
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        await self._stop()

    def _auth_env(self) -> dict:
        env = dict(os.environ)
        env["DORL_ZENOH_USER"] = self.creds.user
        env["DORL_ZENOH_PASSWORD"] = self.creds.password
        return env

    async def _start(self) -> None:
        spec = self.spec
        if spec.connect is not None:
            await self._attach()
            return
        needs_netns = spec.netns or (spec.faults is not None and spec.faults.needs_netns)
        if needs_netns:
            from dorl_runtime.swarm.netns import Topology

            self.topology = Topology(list(spec.agents))
            self.topology.__enter__()
            self.port = 7447
            listen = [f"tcp/0.0.0.0:{self.port}"]
        else:
            self.port = free_port()
            listen = [f"tcp/127.0.0.1:{self.port}"]
        listen.append(f"unixsock-stream/{self.socket_path}")
        if self.topology is not None:
            await self._start_relays()
        argv = dorl_command("router", "--lease-ms", str(spec.lease_ms), *sum((["--listen", l] for l in listen), []))
        import subprocess

        router = self.children.spawn(
            "router", argv, env=self._auth_env(), stdout=subprocess.PIPE,
            netns=self.topology.router_ns if self.topology else None,
        )
        await self._wait_router(router)
        self.session = open_session(ZenohOptions(
            mode="client", connect=(f"unixsock-stream/{self.socket_path}",), lease_ms=spec.lease_ms,
            credentials=self.creds,
        ))
        self._subscribe()
        for a in spec.agents:
            self.spawn_agent(a)
        await self.wait_formed(spec.agents, spec.ready_timeout_s)

    async def _start_relays(self) -> None:
        from dorl_runtime.swarm.netns import netem_available
        from dorl_runtime.swarm.relay import DelayRelay

        faults = self.spec.faults.faults if self.spec.faults else ()
        delayed = [f for f in faults if f.action == "delay"]
        if not delayed or netem_available():
            return
        victims: set[int] = set()
        for f in delayed:
            victims |= set(self.spec.agents) if "root" in f.agents else {int(a) for a in f.agents}
        for a in sorted(victims):
            link = self.topology.links[a]
            relay = DelayRelay(self.topology.router_ns, (link.router_addr, RELAY_PORT), ("127.0.0.1", self.port))
            await relay.start()
            self.relays[a] = relay

    async def _attach(self) -> None:
        """Join a running swarm as an observer and wait until its agents form the tree."""
        self.session = open_session(ZenohOptions(
            mode="client", connect=(self.spec.connect,), lease_ms=self.spec.lease_ms,
            credentials=self.spec.credentials,
        ))
        self._subscribe()
        await self.wait_formed(self.spec.agents, self.spec.ready_timeout_s)

    def _subscribe(self) -> None:
        loop = asyncio.get_running_loop()

        def on_report(sample) -> None:
            try:
                loop.call_soon_threadsafe(self._queue.put_nowait, (str(sample.key_expr), bytes(sample.payload.to_bytes())))
            except RuntimeError:
                pass

        self._subs.append(self.session.declare_subscriber(self.keys.report_all, on_report))
        self._pump = asyncio.create_task(self._pump_reports())

    async def _wait_router(self, router: Child) -> None:
        loop = asyncio.get_running_loop()
        line = await asyncio.wait_for(loop.run_in_executor(None, router.proc.stdout.readline),
                                      self.spec.ready_timeout_s)
        if not line.startswith(b"dorl-router ready"):
            raise SwarmError(f"router did not start (exit {router.proc.poll()}); see {self.children.log_dir}/router.log")

    def agent_argv(self, agent: int) -> list[str]:
        spec = self.spec
        if agent in self.relays:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{RELAY_PORT}"
        elif self.topology is not None:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{self.port}"
        else:
            endpoint = f"tcp/127.0.0.1:{self.port}"
        # The lean entry point: same options as `dorl agent`, without the rest of the CLI.
        argv = [
            sys.executable, "-m", "dorl_runtime.agent", "--id", str(agent), "--swarm", spec.swarm, "--connect", endpoint,
            "--dataset", str(spec.dataset), "--lease-ms", str(spec.lease_ms),
            "--epos-timeout", str(spec.epos_timeout_s),
        ]
        if spec.max_plans is not None:
            argv += ["--plans", str(spec.max_plans)]
        if spec.target is not None:
            argv += ["--target", str(spec.target)]
        return argv

    def spawn_agent(self, agent: int) -> Child:
        # Spawned from the loop's (main) thread: PR_SET_PDEATHSIG follows the spawning thread.
        return self.children.spawn(
            f"agent-{agent}", self.agent_argv(agent), env=self._auth_env(),
            netns=self.topology.agent_ns(agent) if self.topology else None,
        )

    async def wait_formed(self, agents: list[int], timeout: float) -> None:
        """Until every listed agent reports the same view: exactly these agents."""
        want = digest(agents)
        deadline = time.monotonic() + timeout
        q = self.listen()
        try:
            while True:
                if all(self.views.get(a, (0, ""))[1] == want for a in agents):
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    behind = [a for a in agents if self.views.get(a, (0, ""))[1] != want]
                    dead = [c.name for c in self.children.all() if not c.alive()]
                    raise SwarmError(f"swarm did not form within {timeout:.0f}s: agents {behind[:10]} "
                                     f"have another view; exited: {dead[:10]}")
                if not any(a in self.views for a in agents):
                    self.ctl({"cmd": "status"})  # agents that started before our subscriber
                if await _get(q, min(left, 1.0)) is None:
                    self.ctl({"cmd": "status"})
        finally:
            self.unlisten(q)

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
            key, payload = await self._queue.get()
            try:
                env = open_envelope(payload, self.spec.swarm)
                if env.kind is not Kind.REPORT:
                    raise Rejected("bad-kind", env.kind.name)
                body = unpack_map(env.body, {"ev": str, "agent": int})
            except Rejected as rej:
                log.warning("report rejected", key=key, reason=rej.reason)
                continue
            if body["ev"] == "view" and isinstance(body.get("digest"), str):
                self.views[body["agent"]] = (body.get("members", 0), body["digest"])
                if isinstance(body.get("sparse"), bool):
                    self.sparse[body["agent"]] = body["sparse"]
            for q in self._listeners:
                q.put_nowait(body)

    def ctl(self, body: dict, run: int = -1) -> None:
        import zenoh

        env = Envelope(self.spec.swarm, Kind.CTL, CTL_SENDER, 0, run, 0, "", -1, pack_map(body))
        self.session.put(self.keys.ctl, env.encode(), congestion_control=zenoh.CongestionControl.BLOCK)

    # --- runs -----------------------------------------------------------------------------------

    def alive_agents(self) -> list[int]:
        if self.spec.connect is not None:
            return list(self.spec.agents)
        out = []
        for a in self.spec.agents:
            c = self.children.get(f"agent-{a}")
            if c is not None and c.alive() and not c.frozen:
                out.append(a)
        return out

    async def run(self, run: int | None = None) -> RunReport:
        spec = self.spec
        run = self.run_counter if run is None else run
        self.run_counter = run + 1
        # A restarted or unfrozen agent must be back in every view before the run starts.
        members = self.alive_agents()
        cut: set[int] = set()  # agents behind a cut link right now
        await self.wait_formed(members, spec.ready_timeout_s)
        report = RunReport(run)
        faults = spec.faults.for_run(run) if spec.faults else []
        records = [FaultRecord(f, []) for f in faults]
        report.faults = records
        meter = None
        link0 = None
        if self.topology is not None:
            link0 = self.topology.link_bytes()
        elif self.spec.connect is None:
            meter = TcpMeter(self.port)
            meter.start()
        q = self.listen()
        epos = spec.epos
        kinds = [self.sparse[a] for a in members if a in self.sparse]
        body = {"cmd": "run", "run": run, "mode": spec.mode, "warm": spec.warm_repair, "epos": {
            "global_cost": epos.global_cost, "local_cost": epos.local_cost,
            # one weight, or one per agent in dataset order (each agent takes its own)
            "alpha": list(epos.alpha) if isinstance(epos.alpha, tuple) else float(epos.alpha),
            "beta": list(epos.beta) if isinstance(epos.beta, tuple) else float(epos.beta),
            "iterations": epos.iterations, "children": epos.children, "seed": epos.seed,
            "timeout": epos.timeout or spec.epos_timeout_s, "converge_after": epos.converge_after,
            "arithmetic": epos.arithmetic,
            # agreed for the run: every agent decides with the same cost model
            "all_sparse": all(kinds) if len(kinds) == len(members) else None,
        }}
        t0 = time.time()
        loop = asyncio.get_running_loop()
        pending: list[asyncio.TimerHandle] = []
        undo: list[asyncio.TimerHandle] = []

        def fire(rec: FaultRecord) -> None:
            self._apply_fault(rec, members, report, cut)
            if rec.fault.duration_s is not None and rec.applied_t is not None:
                undo.append(loop.call_later(rec.fault.duration_s, self._undo_fault, rec))

        for rec in records:
            if rec.fault.at_s is not None:
                pending.append(loop.call_later(rec.fault.at_s, fire, rec))
        self.ctl(body, run)
        started: set[int] = set()
        resend_at = time.monotonic() + 1.0
        done: dict[int, dict] = {}
        iterations: dict[int, dict] = {}
        order: list[dict] = []
        root_members: list[int] | None = None
        deadline = time.monotonic() + spec.run_timeout_s
        try:
            while True:
                expected = set(root_members) if root_members is not None else None
                if expected is not None and expected <= set(done):
                    report.completed = True
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("run timed out", run=run, done=len(done))
                    break
                if meter is not None:
                    meter.poll()
                if time.monotonic() > resend_at and not set(members) <= started | set(done):
                    # A run command that did not reach every agent is sent again (agents that
                    # have it refuse the repeat as a stale run); bounded by the run timeout.
                    self.ctl(body, run)
                    resend_at = time.monotonic() + 1.0
                ev = await _get(q, min(left, 0.25))
                if ev is None:
                    continue
                if ev.get("run") != run:
                    continue
                kind = ev["ev"]
                if kind == "started":
                    started.add(ev["agent"])
                elif kind == "iteration":
                    order.append(ev)
                    iterations[ev["iteration"]] = ev
                    for rec in records:
                        if rec.fault.at_iteration is not None and rec.applied_t is None and rec.skipped is None \
                                and ev["iteration"] + 1 >= rec.fault.at_iteration:
                            fire(rec)
                    for rec in records:
                        if rec.epoch is not None and rec.repair_s is None and ev.get("epoch", 0) >= rec.epoch:
                            rec.repair_s = ev["t"] - rec.applied_t
                elif kind == "detect":
                    gone = set(ev.get("gone") or [])
                    for rec in records:
                        if rec.applied_t is not None and rec.detect_s is None and gone & set(rec.targets):
                            rec.detect_s = ev["t"] - rec.applied_t
                            rec.epoch = ev.get("epoch")
                elif kind == "resume":
                    for rec in records:
                        if rec.epoch is not None and rec.resume_s is None and ev.get("epoch", 0) >= rec.epoch:
                            rec.resume_s = ev["t"] - rec.applied_t
                elif kind == "done":
                    done[ev["agent"]] = ev
                    if isinstance(ev.get("members"), list):
                        root_members = [int(m) for m in ev["members"]]
        finally:
            self.unlisten(q)
            for h in pending:
                h.cancel()
        report.wall_s = (max((d["t"] for d in done.values()), default=time.time())) - t0
        # Undo what is still in force so the next run starts from a whole swarm.
        for h in undo:
            h.cancel()
        for rec in records:
            if rec.applied_t is not None and rec.undone_t is None and rec.fault.action in ("freeze", "partition", "delay", "loss"):
                self._undo_fault(rec)
        self._collect(report, order, done, root_members, members)
        if records and spec.dataset:
            report.fault_free_global_cost = self._fault_free_cost()
        if meter is not None:
            meter.poll()
            sent, recv = meter.total()
            report.wire_bytes = {"source": "tcp", "router_to_agents": sent, "agents_to_router": recv,
                                 "total": sent + recv}
        elif self.topology is not None and link0 is not None:
            link1 = self.topology.link_bytes()
            tx = sum(link1[a][0] - link0.get(a, (0, 0))[0] for a in link1)
            rx = sum(link1[a][1] - link0.get(a, (0, 0))[1] for a in link1)
            report.wire_bytes = {"source": "veth", "router_to_agents": tx, "agents_to_router": rx, "total": tx + rx}
        return report

    def _collect(self, report: RunReport, order: list[dict], done: dict[int, dict],
                 root_members: list[int] | None, members: list[int]) -> None:
        # The root's per-iteration reports, in the order they happened (after a repair an
        # iteration number can repeat: the resumed view redoes it).
        for ev in order:
            report.global_cost.append(ev["global_cost"])
            report.local_cost.append(ev["local_cost"])
            report.unfairness.append(ev["unfairness"])
            report.iteration_t.append(ev["t"])
            report.epochs.append(ev.get("epoch", 0))
        # An iteration reported twice was redone after a repair (the view resumed before it).
        report.iterations_redone = len(order) - len({ev["iteration"] for ev in order})
        report.survivors = sorted(root_members or done)
        last: dict[int, int] = {}
        its = sorted({int(k) for d in done.values() for k in d.get("selected", {})})
        for it in its:
            for a, d in done.items():
                plan = d.get("selected", {}).get(str(it))
                if plan is not None:
                    last[a] = plan
            report.selected.append([last.get(a, -1) for a in sorted(members)])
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

    def _fault_free_cost(self) -> float | None:
        """The final global cost of the same run without faults (in-process cores, same seed)."""
        if not hasattr(self, "_reference_cost"):
            from dataclasses import replace

            from dorl_runtime.epos.dataset import read_dataset
            from dorl_runtime.epos.engine import run_cores

            problem = read_dataset(self.spec.dataset, max_plans=self.spec.max_plans, target=self.spec.target,
                                   need_target=self.spec.epos.global_cost != "var").problem()
            ref = run_cores(problem, replace(self.spec.epos, timeout=None))
            self._reference_cost = ref.global_cost[-1] if ref.global_cost else None
        return self._reference_cost

    # --- faults ---------------------------------------------------------------------------------

    def _targets(self, fault: Fault, members: list[int]) -> list[int]:
        out = []
        for a in fault.agents:
            if a == "root":
                alive = [m for m in members if m in self.alive_agents()]
                out.append(max(alive))  # the tree's position 0 is the highest id
            else:
                out.append(int(a))
        return out

    def _apply_fault(self, rec: FaultRecord, members: list[int], report: RunReport, cut: set) -> None:
        f = rec.fault
        rec.targets = self._targets(f, members)
        t0 = time.time()  # before acting: a killed agent's socket closes, and is noticed, at once
        try:
            for a in rec.targets:
                child = self.children.get(f"agent-{a}")
                if f.action == "kill":
                    if child is not None:
                        child.kill()
                elif f.action == "freeze":
                    if child is not None:
                        child.freeze()
                elif f.action == "unfreeze":
                    if child is not None:
                        child.unfreeze()
                elif f.action == "restart":
                    if child is None or not child.alive():
                        self.spawn_agent(a)
                else:
                    topo = self._need_topology(f.action)
                    if f.action == "partition":
                        topo.partition(a)
                        cut.add(a)
                        rec.method = "link-down"
                    elif f.action == "heal":
                        topo.heal(a)
                        cut.discard(a)
                        rec.method = "link-up"
                    elif f.action == "delay":
                        if a in self.relays:
                            self.relays[a].set_delay(f.delay_ms)
                            rec.method = "relay"
                        else:
                            rec.method = topo.shape(a, delay_ms=f.delay_ms)
                    elif f.action == "loss":
                        rec.method = topo.shape(a, loss_pct=f.loss_pct)
                    elif f.action == "clear":
                        if a in self.relays:
                            self.relays[a].set_delay(0.0)
                        topo.unshape(a)
        except Exception as err:  # a fault that cannot be applied is reported, not fatal
            rec.skipped = str(err)
            log.warning("fault not applied", fault=f.describe(), reason=str(err))
            return
        rec.applied_t = t0
        log.info("fault applied", fault=f.describe(), agents=rec.targets)

    def _undo_fault(self, rec: FaultRecord) -> None:
        from dorl_runtime.swarm.faults import UNDO

        action = UNDO.get(rec.fault.action)
        if action is None or rec.undone_t is not None:
            return
        undo = Fault(action, rec.fault.run, 0.0, None, tuple(rec.targets), index=rec.fault.index)
        sub = FaultRecord(undo, [])
        self._apply_fault(sub, rec.targets, RunReport(-1), set())
        rec.undone_t = sub.applied_t

    def _need_topology(self, action: str):
        if self.topology is None:
            raise RuntimeError(f"{action} needs agents on network namespaces (--netns)")
        return self.topology

    # --- shutdown -------------------------------------------------------------------------------

    async def _stop(self) -> None:
        if self.session is not None and self.spec.connect is None:
            try:
                self.ctl({"cmd": "stop"})
            except Exception:
                pass
        # Stop the children first: the session's close would otherwise wait on their links.
        self.children.stop_all()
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
        for relay in self.relays.values():
            await relay.close()
        self.relays.clear()
        if self.topology is not None:
            self.topology.close()
            self.topology = None
        shutil.rmtree(self._tmp, ignore_errors=True)


async def swarm_up(spec: SwarmSpec, runs: int) -> list[RunReport]:
    async with Swarm(spec) as swarm:
        return [await swarm.run(r) for r in range(runs)]
