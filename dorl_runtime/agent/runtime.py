"""The agent's runtime state machine around the EPOS core: which run and which view a message
belongs to, and the commands of the orchestrator.

This is the part of an agent process that is neither EPOS nor Zenoh. It decides which run and
which view a message belongs to, keeps the view in step with liveliness, and turns the core's
effects into puts and timers — but it does that through three callables (`put`, `set_timer`,
`cancel_timer`) and takes time as an argument, so tests can drive it without a network.
The work is shared with three helpers it owns: `TreeRuns` (runs.py: the core of a tree run and
its effects), `ViewAgreement` (view_agreement.py: the new view after a departure) and, in the
comparison mode, `AllToAll` (alltoall.py).

Fencing. Every payload is an `Envelope` (run, view epoch, view digest). A message of another
run, of an older epoch, or of the same epoch but another member set is dropped with a counted
reason; one of a newer epoch or a run not yet started is held (bounded) until this agent gets
there, and the sender of a newer view's message is asked which view that is, in case this agent
never gets there on its own (view_agreement.py, "Healing"). The core fences once more on its own
fields.

Senders. A message counts as agent k's only when the key it came on names k as its writer (the
router lets only agent k's user write there, agent/roles.py) and its envelope's incarnation is
the one k's liveliness token holds now: a message of an earlier lifetime of k is refused
("stale-incarnation"), one of a later lifetime is held until its token is seen. Liveliness of an
id that is not one of the swarm's is ignored ("unknown-agent"): a phantom cannot change a view.

Agents that join during a run take part from the next run. A run's members are the agents alive
when it starts, narrowed to `eligible` when that is set: a flying drone's flight loop sets it at
each episode start to the drones alive then, and every departure removes one for the rest of the
episode, so a drone that comes back mid-episode (thawed, healed) is in no survivor's runs until
the next episode start (agent/flight.py).

Epochs are counted against the swarm's ids (`AgentData.dataset_ids`), not against the members a
run started with: a view's epoch is a function of its member set, so an agent that starts a run
just after a departure is in the same view, at the same epoch, as one that started just before
and has repaired since (view_agreement.py reconciles their iterations).

`on_out_of_step(what, run)` tells a flight loop that this agent may be behind the swarm: it held
a message of a later run ("held"), or its run lost its majority ("isolated").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dorl_runtime.agent.alltoall import AllToAll
from dorl_runtime.agent.commands import CTL_SENDER, RunCommand
from dorl_runtime.agent.envelope import (
    Envelope, EnvelopeRejected, Kind, open_envelope, pack_envelope, pack_map, unpack_map,
)
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import Membership, digest
from dorl_runtime.agent.meter import Meter
from dorl_runtime.agent.runs import RunState, TreeRuns
from dorl_runtime.agent.view_agreement import ViewAgreement
from dorl_runtime.epos import wire
from dorl_runtime.epos.dataset import agent_ids, find_target, plans_path, read_plans, read_target
from dorl_runtime.epos.messages import Deliver, TimerFired, Up
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.logs import get_logger

MAX_HELD = 512  # messages held for a future run or view before the oldest is dropped
# ... and their bytes: 512 envelopes of up to 1 MiB each would be half a gigabyte (issue 12)
MAX_HELD_BYTES = 8 << 20


@dataclass(frozen=True, slots=True)
class AgentData:
    """What one agent knows privately (its plans) and publicly (the goal, the dataset's ids).

    A flying drone has no plans or goal of its own here: it brings new ones to every run
    (`AgentRuntime.start_run(..., plans=, goal=)`); `dataset_ids` are then the swarm's drones."""

    agent: int
    plans: PlanSet | None
    goal: np.ndarray | None
    dataset_ids: tuple[int, ...]

    @classmethod
    def from_dataset(cls, folder: str | Path, agent: int, max_plans: int | None = None,
                     target: str | Path | None = None) -> AgentData:
        folder = Path(folder)
        path = plans_path(folder, agent)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: this agent has no plans file in the dataset")
        values, costs = read_plans(path, max_plans)
        target = Path(target) if target is not None else find_target(folder)
        goal = read_target(target) if target is not None else None
        return cls(agent, PlanSet.from_dense_auto(values, costs), goal, agent_ids(folder))


class AgentRuntime:
    """One agent's runtime; the process driver feeds it samples, timer firings and a clock."""

    def __init__(
        self,
        data: AgentData,
        keys: Keys,
        incarnation: int,
        *,
        put: Callable[[str, bytes], None],
        set_timer: Callable[[object, float], None],
        cancel_timer: Callable[[object], None],
        epos_timeout_s: float = 1.0,
        sync_resend_s: float = 0.5,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.id = data.agent
        self.name = str(data.agent)
        self.data = data
        self.keys = keys
        self.incarnation = incarnation
        self._put = put
        self._set_timer = set_timer
        self._cancel_timer = cancel_timer
        self.epos_timeout_s = epos_timeout_s
        self.sync_resend_s = sync_resend_s
        self.clock = clock
        self.membership = Membership()
        self.meter = Meter()
        # the EPOS vectors this agent sent and received last: a settled tree's are mostly the same
        self.encoder = wire.Encoder()
        self.decoder = wire.Decoder()
        self.state: RunState | None = None  # the current tree run
        self.a2a: AllToAll | None = None  # the current all-to-all comparison run
        self.runs = TreeRuns(self)
        self.agreement = ViewAgreement(self)
        self._held: list[Envelope] = []
        self._held_bytes = 0
        self._timers: set = set()
        self.stop_requested = False
        # Called with (RunState, Finished) when a tree run ends here: a flying drone's flight loop
        # waits on its runs through it (agent/flight.py).
        self.on_run_finished: Callable[[RunState, object], None] | None = None
        # A flying drone runs two EPOS runs a period; the orchestrator then hears of its
        # episodes (agent/flight.py), not of every run's start, iterations and end.
        self.run_reports = True
        # The drones a run may include (None: every agent alive); departures leave it for good.
        self.eligible: set[int] | None = None
        self.on_out_of_step: Callable[[str, int], None] | None = None
        # A flying drone's flight loop takes the welcomes of the swarm (agent/flight.py).
        self.on_welcome: Callable[[Envelope], None] | None = None
        self.log = get_logger("dorl.agent").bind(agent=self.id)
        self._reject_logged: dict[str, int] = {}

    # --- inputs ---------------------------------------------------------------------------------

    def on_liveliness(self, key: str, deleted: bool) -> None:
        parsed = self.keys.parse_alive(key)
        if parsed is None or not parsed[0].isdigit():
            self.reject("bad-liveliness-key", key)
            return
        agent, inc = int(parsed[0]), parsed[1]
        if agent not in self.data.dataset_ids:
            self.reject("unknown-agent", key)
            return
        changed = (self.membership.delete if deleted else self.membership.put)(str(agent), inc)
        if not changed:
            return
        if deleted and self.eligible is not None:
            self.eligible.discard(agent)
        self._report_view()
        st = self.state
        if st is not None and not st.finished and deleted and agent in st.view.members:
            self.agreement.on_departure(st)
        elif st is not None and not st.finished and not deleted:
            self.agreement.on_return(st, agent)  # a cut-off agent heals (view_agreement.py)
        if not deleted and any(env.sender == str(agent) for env in self._held):
            self.replay()  # that lifetime's held messages can be judged now

    def on_payload(self, channel: str, key: str, payload: bytes) -> None:
        """One sample from a subscriber; remote input never raises."""
        self.meter.received(key, len(payload))
        env = None
        try:
            env = open_envelope(payload, self.keys.swarm)
            self._dispatch(channel, key, env)
        except _NotYet:
            self.hold(env)
        except EnvelopeRejected as rej:
            self.reject(rej.reason, rej.detail)

    def on_timer(self, token) -> None:
        self._timers.discard(token)
        kind = token[0]
        if kind == "share":
            if self.a2a is not None and self.a2a.st.run == token[1]:
                self.a2a.on_timer(token[2])
            return
        st = self.state
        if st is None or token[1] != st.run or st.finished:
            return
        if kind == "core" and st.core is not None:
            self.runs.apply(st, st.core.handle(TimerFired(token[2], self.clock())))
        elif kind == "sync":
            self.agreement.on_sync_timer(st, token[2])
        elif kind == "heal":
            self.agreement.on_heal_timer(st)
        elif kind == "ask":
            self.agreement.ask(st, token[2], again=True)

    # --- dispatch -------------------------------------------------------------------------------

    def _dispatch(self, channel: str, key: str, env: Envelope) -> None:
        if channel == "ctl":
            if env.kind is not Kind.CTL or env.sender != CTL_SENDER:
                raise EnvelopeRejected("bad-kind", f"{env.kind.name} from {env.sender} on ctl")
            self._on_ctl(env)
            return
        if channel == "share":
            if env.kind is not Kind.SHARE:
                raise EnvelopeRejected("bad-kind", f"{env.kind.name} on share")
            self._check_sender(key, env)
            if self.a2a is None or env.run > self.a2a.st.run:
                self.hold(env)
            else:
                self.a2a.on_share(env)
            return
        if channel != "epos" or env.kind not in (Kind.EPOS, Kind.VIEW, Kind.WELCOME):
            raise EnvelopeRejected("bad-kind", f"{env.kind.name} on {channel}")
        if not env.sender.isdigit():
            raise EnvelopeRejected("bad-sender", env.sender[:20])
        self._check_sender(key, env)
        if env.kind is Kind.WELCOME:  # of no run: the flight loop's (a drone taken back mid-episode)
            if self.on_welcome is None:
                raise EnvelopeRejected("bad-kind", "WELCOME to an agent that does not fly")
            self.on_welcome(env)
            return
        st = self.state
        if st is None or env.run > st.run:
            self.hold(env)
            return
        if env.run < st.run:
            raise EnvelopeRejected("stale-run", f"run {env.run} < {st.run}")
        if st.finished:
            raise EnvelopeRejected("run-finished", f"run {env.run}")
        if env.kind is Kind.VIEW:
            self.agreement.on_message(st, env)
            return
        self._deliver(st, key, env)

    def _deliver(self, st: RunState, key: str, env: Envelope) -> None:
        """An EPOS message of the current run: fenced on its view, then handed to the core."""
        if env.epoch < st.view.epoch:
            if self.start_wider(st, env):
                self._deliver(self.state, key, env)
                return
            raise EnvelopeRejected("stale-epoch", f"epoch {env.epoch} < {st.view.epoch}")
        if env.epoch > st.resumed_epoch:
            self.hold(env)  # a newer view than this agent has resumed in
            if env.epoch > st.view.epoch:  # ... and newer than the one it is agreeing on: ask which
                self.agreement.ask(st, int(env.sender))
            return
        if env.view != st.view.digest:
            raise EnvelopeRejected("other-view", f"view {env.view} != {st.view.digest}")
        if int(env.sender) not in st.view.members:
            raise EnvelopeRejected("not-member", env.sender)
        try:
            msg = self.decoder.decode(env.body)
        except wire.WireError as err:
            raise EnvelopeRejected("bad-body", str(err)[:80]) from None
        if (msg.run, msg.epoch, msg.iteration, msg.sender) != (env.run, env.epoch, env.iteration, int(env.sender)):
            raise EnvelopeRejected("envelope-mismatch", "body fields differ from the envelope")
        expected_phase = "up" if isinstance(msg, Up) else "down"
        if self.keys.phase_of(key) != expected_phase:
            raise EnvelopeRejected("wrong-key", f"{type(msg).__name__} on {key}")
        if st.core is None:
            raise EnvelopeRejected("no-core", "run not started")
        self.runs.apply(st, st.core.handle(Deliver(msg, self.clock())))

    def _check_sender(self, key: str, env: Envelope) -> None:
        """The envelope speaks for the key's writer, in that writer's current lifetime."""
        if env.sender != self.keys.last_chunk(key):
            raise EnvelopeRejected("sender-mismatch", f"{env.sender[:20]} on {key[-40:]}")
        known = self.membership.incarnation(env.sender)
        if known is not None and env.incarnation < known:
            raise EnvelopeRejected("stale-incarnation", f"{env.sender} incarnation {env.incarnation} < {known}")
        if known is None or env.incarnation > known:
            # a lifetime whose token this agent has not seen (yet): kept until it is, like a later run
            raise _NotYet()

    def hold(self, env: Envelope) -> None:
        """Keep a message for a run, view or sender lifetime this agent has not reached yet; the
        oldest go first beyond MAX_HELD messages or MAX_HELD_BYTES."""
        self._held.append(env)
        self._held_bytes += len(env.body)
        if self.on_out_of_step is not None:
            self.on_out_of_step("held", env.run)
        while len(self._held) > MAX_HELD or self._held_bytes > MAX_HELD_BYTES:
            dropped = self._held.pop(0)
            self._held_bytes -= len(dropped.body)
            self.reject("held-overflow", f"run {dropped.run} epoch {dropped.epoch}")

    @property
    def held_bytes(self) -> int:
        return self._held_bytes

    def replay(self) -> None:
        """Dispatch the held messages again (after a start, a new view or a new incarnation)."""
        held, self._held, self._held_bytes = self._held, [], 0
        for env in held:
            try:
                if env.kind is Kind.SHARE:
                    self._dispatch("share", self.keys.share(env.sender), env)
                    continue
                self._dispatch("epos", self.keys.epos(self.name, _phase_of_env(env), env.sender), env)
            except _NotYet:
                self.hold(env)
            except EnvelopeRejected as rej:
                self.reject(rej.reason, rej.detail)

    # --- control --------------------------------------------------------------------------------

    def _on_ctl(self, env: Envelope) -> None:
        body = unpack_map(env.body, {"cmd": str})
        cmd = body["cmd"]
        if cmd == "stop":
            self.stop_requested = True
        elif cmd == "status":
            self._report_view()
        elif cmd == "run":
            command = RunCommand.from_map(body)
            try:
                if command.mode == "all-to-all":
                    self.start_all_to_all(command.run, command.epos)
                else:
                    self.start_run(command.run, command.epos, all_sparse=command.all_sparse, warm=command.warm)
            except EnvelopeRejected as rej:
                if rej.reason == "stale-run":  # said at once: the orchestrator need not wait out its timeout
                    self.report({"ev": "refused", "run": command.run, "reason": rej.reason, "detail": rej.detail})
                raise
        else:
            raise EnvelopeRejected("bad-body", f"unknown command {cmd[:20]!r}")

    def start_run(self, run: int, config: EposConfig, *, all_sparse: bool | None = None,
                  warm: bool = True, plans: PlanSet | None = None, goal: np.ndarray | None = None) -> None:
        """Start tree run `run` over the agents alive now (this one included), with the
        dataset's plans and goal or, for a flying drone, this run's own."""
        self._refuse_old_run(run)
        self.a2a = None
        self.cancel_timers()
        members = self.run_members()
        plans = plans if plans is not None else self.data.plans
        if plans is None:
            raise EnvelopeRejected("no-plans", f"run {run}: this agent has no plans of its own")
        self.state = self.runs.new_state(run, config, members, all_sparse=all_sparse, warm=warm, plans=plans,
                                         goal=goal if goal is not None else self.data.goal)
        self.runs.begin(self.state)
        self.replay()

    def start_wider(self, st: RunState, env: Envelope) -> bool:
        """Start run `st` over in the view of everyone alive now, when a member's message says it
        runs in exactly that view while this agent started in a smaller one and has not moved:
        its link had lapsed just before the run command, so it started short of peers that never
        saw it go. No iteration can have completed without it, so nothing is lost; left alone, it
        would refuse their messages as stale and they would wait on it until the run timed out.
        The sender must be in this agent's own start view: an agent that was away when the others
        started (thawed, healed) starts the run in a view of everyone, and that view must stay its
        own until the next run."""
        if not st.fresh or st.isolated or st.core is None or st.core.iteration > 0:
            return False
        members = self.run_members()
        if (int(env.sender) not in st.view.members or not set(st.view.members) < set(members)
                or env.epoch != self.epoch_of(members) or env.view != digest(members)):
            return False
        self.log.info("run started over in a wider view", run=st.run, members=len(members), was=len(st.view.members))
        self.cancel_timers(run=st.run)
        self.state = self.runs.new_state(st.run, st.config, members, all_sparse=st.all_sparse, warm=st.warm,
                                         plans=st.plans, goal=st.goal)
        self.runs.begin(self.state)
        self.replay()
        return True

    def run_members(self) -> tuple[int, ...]:
        """Who a run started now takes part with: the agents alive (and eligible), this one included."""
        alive = {int(m) for m in self.membership.members if m.isdigit()}
        if self.eligible is not None:
            alive &= self.eligible
        return tuple(sorted(alive | {self.id}))

    def epoch_of(self, members) -> int:
        """A view's epoch: how many of the swarm's ids it lacks, so one member set has one epoch on
        every agent, however many departures each saw during the run."""
        ids = self.data.dataset_ids
        return max(0, len(ids) - len(members)) if self.id in ids else 0

    def start_all_to_all(self, run: int, config: EposConfig) -> None:
        self._refuse_old_run(run)
        self.cancel_timers()
        self.state = None
        self.meter.reset()
        self.a2a = AllToAll(self, run, config)
        self.report({"ev": "started", "run": run, "members": len(self.a2a.st.members), "mode": "all-to-all"})
        self.a2a.start()
        self.replay()

    def _refuse_old_run(self, run: int) -> None:
        last = max(self.state.run if self.state else -1, self.a2a.st.run if self.a2a else -1)
        if run <= last:
            raise EnvelopeRejected("stale-run", f"run command {run} after {last}")

    # --- outputs --------------------------------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        self._put(key, payload)

    def put_env(self, kind: Kind, to: int, phase: str, run: int, epoch: int, view: str,
                iteration: int, body: bytes) -> int:
        """An enveloped message on agent `to`'s key for `phase`, metered as sent; its bytes."""
        payload = pack_envelope(self.keys.swarm, kind, self.name, self.incarnation, run, epoch, view, iteration, body)
        key = self.keys.epos(str(to), phase, self.name)
        self.meter.sent(key, phase, iteration, len(payload))
        self._put(key, payload)
        return len(payload)

    def set_timer(self, token: tuple, delay: float) -> None:
        self._timers.add(token)
        self._set_timer(token, delay)

    def cancel_timer(self, token: tuple) -> None:
        if token in self._timers:
            self._timers.discard(token)
            self._cancel_timer(token)

    def cancel_timers(self, run: int | None = None) -> None:
        """Every timer this runtime set, or only those of `run`."""
        for token in [t for t in self._timers if run is None or t[1] == run]:
            self._timers.discard(token)
            self._cancel_timer(token)

    def report(self, body: dict) -> None:
        body.setdefault("t", self.clock())
        body["agent"] = self.id
        body["incarnation"] = self.incarnation
        body["rejected"] = sum(self.meter.rejected.values())
        env = Envelope(self.keys.swarm, Kind.REPORT, self.name, self.incarnation,
                       self.state.run if self.state else -1, 0, "", -1, pack_map(body))
        self._put(self.keys.report(self.name), env.encode())

    def _report_view(self) -> None:
        body = {"ev": "view", "members": len(self.membership), "digest": self.membership.digest}
        if self.data.plans is not None:
            body["sparse"] = self.data.plans.sparse
        self.report(body)

    def reject(self, reason: str, detail: str = "") -> None:
        self.meter.reject(reason)
        n = self._reject_logged.get(reason, 0) + 1
        self._reject_logged[reason] = n
        # Log every reason the first few times, then sparsely: a flood must not become a log flood.
        if n <= 3 or n % 1000 == 0:
            self.log.warning("rejected", reason=reason, detail=detail[:120], count=n)


class _NotYet(Exception):
    """A message of a sender lifetime not yet seen in liveliness: held, not refused."""


def _phase_of_env(env: Envelope) -> str:
    if env.kind is Kind.VIEW:
        return "view"
    if env.kind is Kind.WELCOME:
        return "welcome"
    try:
        return "up" if isinstance(wire.decode(env.body), Up) else "down"
    except wire.WireError:
        return "other"
