"""The agent's runtime state machine around the EPOS core: runs, views, fencing, view agreement.

This is the part of an agent process that is neither EPOS nor Zenoh. It decides which run and
which view a message belongs to, keeps the view in step with liveliness, and turns the core's
effects into puts and timers — but it does that through three callables (`put`, `set_timer`,
`cancel_timer`) and takes time as an argument, so tests can drive it without a network.

Fencing. Every payload is an `Envelope` (run, view epoch, view digest). A message of another
run, of an older epoch, or of the same epoch but another member set is dropped with a counted
reason; one of a newer epoch or a run not yet started is held (bounded) until this agent gets
there. The core fences once more on its own fields.

View agreement. When a member of the running view leaves, every survivor computes the same
new view — the run's members minus the departed, epoch = how many have left — and sends the new
view's root a SYNC with the iteration its core is at. The root waits for every survivor, then
sends RESUME with the smallest of those iterations (so nobody skips one), and every core gets
`MembershipChanged(epoch, members, iteration)`. A RESUME that arrives before this agent noticed
the departure itself is accepted when its members are a subset of the current view. SYNCs are
resent until RESUME arrives; a duplicate SYNC after RESUME gets RESUME again. A survivor set
without a strict majority of the run's members does not resume: an agent cut off from the
router sees everybody leave and must not carry on alone.

Agents that join during a run take part from the next run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dorl_runtime.agent.envelope import Envelope, Kind, Rejected, open_envelope, pack_map, unpack_map
from dorl_runtime.agent.keys import Keys
from dorl_runtime.agent.membership import Membership, View
from dorl_runtime.agent.meter import Meter
from dorl_runtime.epos import wire
from dorl_runtime.epos.core import EposAgent
from dorl_runtime.epos.costs import global_cost, local_cost_sum
from dorl_runtime.epos.dataset import find_target, read_plans, read_target
from dorl_runtime.epos.messages import (
    CancelTimer, Deliver, Finished, GlobalResponse, MembershipChanged, PlanSelected,
    Rejected as CoreRejected, Send, SetTimer, Stalled, Start, TimerFired, Up,
)
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.logs import get_logger

CTL_SENDER = "ctl"
MAX_HELD = 512  # messages held for a future run or view before the oldest is dropped
_EPOS_FIELDS = {
    "global_cost": str, "local_cost": str, "iterations": int, "children": int, "seed": int,
}


@dataclass(frozen=True, slots=True)
class AgentData:
    """What one agent knows privately (its plans) and publicly (the goal, the dataset's ids)."""

    agent: int
    plans: PlanSet
    goal: np.ndarray | None
    dataset_ids: tuple[int, ...]

    @classmethod
    def from_dataset(cls, folder: str | Path, agent: int, max_plans: int | None = None,
                     target: str | Path | None = None) -> "AgentData":
        folder = Path(folder)
        path = folder / f"agent_{agent}.plans"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: this agent has no plans file in the dataset")
        values, costs = read_plans(path, max_plans)
        target = Path(target) if target is not None else find_target(folder)
        goal = read_target(target) if target is not None else None
        ids = tuple(sorted(int(p.name[6:-6]) for p in folder.glob("agent_*.plans") if p.name[6:-6].isdigit()))
        return cls(agent, PlanSet.from_dense_auto(values, costs), goal, ids)


def epos_config_from_map(obj: dict) -> EposConfig:
    """The EPOS options a `run` command carries (same names as `dorl epos run`)."""
    for name, typ in _EPOS_FIELDS.items():
        if not isinstance(obj.get(name), typ):
            raise Rejected("bad-body", f"epos.{name} missing or not {typ.__name__}")
    def weight(name: str):
        value = obj.get(name, 0.0)
        if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
            return tuple(float(v) for v in value)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise Rejected("bad-body", f"epos.{name} must be a number or a list of numbers")

    try:
        return EposConfig(
            global_cost=obj["global_cost"], local_cost=obj["local_cost"],
            alpha=weight("alpha"), beta=weight("beta"),
            iterations=obj["iterations"], children=obj["children"], seed=obj["seed"],
            timeout=float(obj["timeout"]) if obj.get("timeout") else None,
            converge_after=obj.get("converge_after"),
            arithmetic=obj.get("arithmetic", "auto"),
        )
    except (ValueError, TypeError) as err:
        raise Rejected("bad-body", f"epos options: {err}") from None


@dataclass
class RunState:
    run: int
    config: EposConfig
    start_members: tuple[int, ...]
    view: View
    core: EposAgent | None
    started_wall: float
    selected: dict[int, int] = field(default_factory=dict)
    finished: bool = False
    isolated: bool = False
    syncs: dict[int, int] = field(default_factory=dict)  # as the new root: member → iteration
    resumed_epoch: int = 0  # the last epoch the core was moved to
    resume_sent: dict[int, bytes] = field(default_factory=dict)  # epoch → RESUME body (root)
    detect_wall: float | None = None
    warm: bool = True  # repairs keep the survivors' selections (MembershipChanged.warm)
    redone: int = 0  # iterations some survivor had started and now does again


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
        self.state: RunState | None = None
        self.a2a = None  # the all-to-all comparison run, when that mode is on
        self._held: list[Envelope] = []
        self._timers: set = set()
        self.stop_requested = False
        self.log = get_logger("dorl.agent").bind(agent=self.id)
        self._reject_logged: dict[str, int] = {}

    # --- inputs ---------------------------------------------------------------------------------

    def on_liveliness(self, key: str, deleted: bool) -> None:
        parsed = self.keys.parse_alive(key)
        if parsed is None or not parsed[0].isdigit():
            self.reject("bad-liveliness-key", key)
            return
        agent, inc = int(parsed[0]), parsed[1]
        changed = (self.membership.delete if deleted else self.membership.put)(str(agent), inc)
        if not changed:
            return
        self.report({"ev": "view", "members": len(self.membership), "digest": self.membership.digest,
                     "sparse": self.data.plans.sparse})
        st = self.state
        if st is not None and not st.finished and deleted and agent in st.view.members:
            self._view_lost(st)

    def on_payload(self, channel: str, key: str, payload: bytes) -> None:
        """One sample from a subscriber; remote input never raises."""
        self.meter.received(key, len(payload))
        try:
            env = open_envelope(payload, self.keys.swarm)
            self._dispatch(channel, key, env)
        except Rejected as rej:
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
            self._apply(st, st.core.handle(TimerFired(token[2], self.clock())))
        elif kind == "sync":
            epoch = token[2]
            if st.view.epoch == epoch and st.resumed_epoch < epoch and not st.isolated:
                self._send_sync(st)

    # --- dispatch -------------------------------------------------------------------------------

    def _dispatch(self, channel: str, key: str, env: Envelope) -> None:
        if channel == "ctl":
            if env.kind is not Kind.CTL or env.sender != CTL_SENDER:
                raise Rejected("bad-kind", f"{env.kind.name} from {env.sender} on ctl")
            self._on_ctl(env)
            return
        if channel == "share":
            if env.kind is not Kind.SHARE:
                raise Rejected("bad-kind", f"{env.kind.name} on share")
            if self.a2a is None or env.run > self.a2a.st.run:
                self._hold(env)
            else:
                self.a2a.on_share(env)
            return
        if channel != "epos" or env.kind not in (Kind.EPOS, Kind.VIEW):
            raise Rejected("bad-kind", f"{env.kind.name} on {channel}")
        if not env.sender.isdigit():
            raise Rejected("bad-sender", env.sender[:20])
        st = self.state
        if st is None or env.run > st.run:
            self._hold(env)
            return
        if env.run < st.run:
            raise Rejected("stale-run", f"run {env.run} < {st.run}")
        if st.finished:
            raise Rejected("run-finished", f"run {env.run}")
        if env.kind is Kind.VIEW:
            self._on_view_msg(st, env)
            return
        if env.epoch < st.view.epoch:
            raise Rejected("stale-epoch", f"epoch {env.epoch} < {st.view.epoch}")
        if env.epoch > st.resumed_epoch:
            self._hold(env)  # a newer view than this agent has resumed in
            return
        if env.view != st.view.digest:
            raise Rejected("other-view", f"view {env.view} != {st.view.digest}")
        if int(env.sender) not in st.view.members:
            raise Rejected("not-member", env.sender)
        try:
            msg = wire.decode(env.body)
        except wire.WireError as err:
            raise Rejected("bad-body", str(err)[:80]) from None
        if (msg.run, msg.epoch, msg.iteration, msg.sender) != (env.run, env.epoch, env.iteration, int(env.sender)):
            raise Rejected("envelope-mismatch", "body fields differ from the envelope")
        expected_phase = "up" if isinstance(msg, Up) else "down"
        if self.keys.phase_of(key) != expected_phase:
            raise Rejected("wrong-key", f"{type(msg).__name__} on {key}")
        if st.core is None:
            raise Rejected("no-core", "run not started")
        self._apply(st, st.core.handle(Deliver(msg, self.clock())))

    def _hold(self, env: Envelope) -> None:
        self._held.append(env)
        if len(self._held) > MAX_HELD:
            dropped = self._held.pop(0)
            self.reject("held-overflow", f"run {dropped.run} epoch {dropped.epoch}")

    def _replay(self) -> None:
        held, self._held = self._held, []
        for env in held:
            try:
                if env.kind is Kind.SHARE:
                    self._dispatch("share", self.keys.share(env.sender), env)
                    continue
                self._dispatch("epos", self.keys.epos(self.name, _phase_of_env(env)), env)
            except Rejected as rej:
                self.reject(rej.reason, rej.detail)

    # --- control --------------------------------------------------------------------------------

    def _on_ctl(self, env: Envelope) -> None:
        body = unpack_map(env.body, {"cmd": str})
        cmd = body["cmd"]
        if cmd == "stop":
            self.stop_requested = True
        elif cmd == "status":
            self.report({"ev": "view", "members": len(self.membership), "digest": self.membership.digest,
                         "sparse": self.data.plans.sparse})
        elif cmd == "run":
            body = unpack_map(env.body, {"cmd": str, "run": int, "epos": dict})
            config = epos_config_from_map(body["epos"])
            if body.get("mode") == "all-to-all":
                self.start_all_to_all(body["run"], config)
            else:
                all_sparse = body["epos"].get("all_sparse")
                self.start_run(body["run"], config,
                               all_sparse=all_sparse if isinstance(all_sparse, bool) else None,
                               warm=body.get("warm", True) is not False)
        else:
            raise Rejected("bad-body", f"unknown command {cmd[:20]!r}")

    def start_run(self, run: int, config: EposConfig, *, all_sparse: bool | None = None,
                  warm: bool = True) -> None:
        last = max(self.state.run if self.state else -1, self.a2a.st.run if self.a2a else -1)
        if run <= last:
            raise Rejected("stale-run", f"run command {run} after {last}")
        self.a2a = None
        for token in list(self._timers):
            self._cancel_timer(token)
        self._timers.clear()
        members = tuple(int(m) for m in self.membership.members if m.isdigit())
        if self.id not in members:
            members = tuple(sorted(members + (self.id,)))
        view = View(run, 0, members)
        ids = self.data.dataset_ids if self.id in self.data.dataset_ids else (self.id,)
        # Built exactly as the in-process engine builds it; `all_sparse` is agreed for the run
        # (the orchestrator gathers every agent's plan kind) so all agents share one cost model.
        core = EposAgent.for_agent(
            self.id, self.data.plans, config=config, goal=self.data.goal, ids=ids, members=members,
            all_sparse=all_sparse, run=run, epoch=0,
        )
        self.meter.reset()
        st = RunState(run, config, members, view, core, self.clock(), warm=warm)
        self.state = st
        self.report({"ev": "started", "run": run, "members": len(members), "digest": view.digest})
        self._apply(st, core.handle(Start(self.clock())))
        self._replay()

    def start_all_to_all(self, run: int, config: EposConfig) -> None:
        from dorl_runtime.agent.alltoall import AllToAll

        last = max(self.state.run if self.state else -1, self.a2a.st.run if self.a2a else -1)
        if run <= last:
            raise Rejected("stale-run", f"run command {run} after {last}")
        for token in list(self._timers):
            self._cancel_timer(token)
        self._timers.clear()
        self.state = None
        self.meter.reset()
        self.a2a = AllToAll(self, run, config)
        self.report({"ev": "started", "run": run, "members": len(self.a2a.st.members), "mode": "all-to-all"})
        self.a2a.start()
        self._replay()

    # --- view agreement -------------------------------------------------------------------------

    def _view_lost(self, st: RunState) -> None:
        alive = {int(m) for m in self.membership.members if m.isdigit()}
        survivors = tuple(m for m in st.view.members if m in alive or m == self.id)
        if survivors == st.view.members:
            return
        if st.detect_wall is None or st.resumed_epoch == st.view.epoch:
            st.detect_wall = self.clock()
        epoch = len(st.start_members) - len(survivors)
        gone = sorted(set(st.view.members) - set(survivors))
        st.view = View(st.run, epoch, survivors)
        st.syncs = {}
        if 2 * len(survivors) <= len(st.start_members):
            # Without a majority this agent may be the one cut off: do not carry on alone.
            st.isolated = True
            self.report({"ev": "isolated", "run": st.run, "members": len(survivors)})
            return
        self.report({"ev": "detect", "run": st.run, "epoch": epoch, "members": len(survivors),
                     "digest": st.view.digest, "gone": gone, "t": self.clock()})
        self._send_sync(st)
        self._replay()

    def _root_of(self, members: tuple[int, ...]) -> int:
        return max(members)  # the tree puts the highest id at position 0

    def _send_sync(self, st: RunState) -> None:
        root = self._root_of(st.view.members)
        iteration = st.core.iteration if st.core is not None else 0
        if root == self.id:
            self._on_sync(st, self.id, st.view.epoch, st.view.digest, iteration)
        else:
            body = pack_map({"op": "sync", "iteration": iteration})
            self._send_env(Kind.VIEW, root, "view", st, iteration, body)
        token = ("sync", st.run, st.view.epoch)
        self._timers.add(token)
        self._set_timer(token, self.sync_resend_s)

    def _on_view_msg(self, st: RunState, env: Envelope) -> None:
        body = unpack_map(env.body, {"op": str, "iteration": int})
        sender = int(env.sender)
        if body["op"] == "sync":
            self._on_sync(st, sender, env.epoch, env.view, body["iteration"])
        elif body["op"] == "resume":
            members = body.get("members")
            if not isinstance(members, list) or not all(isinstance(m, int) for m in members):
                raise Rejected("bad-body", "resume without members")
            self._on_resume(st, sender, env.epoch, tuple(members), body["iteration"])
        else:
            raise Rejected("bad-body", f"view op {body['op'][:20]!r}")

    def _on_sync(self, st: RunState, sender: int, epoch: int, view: str, iteration: int) -> None:
        if epoch in st.resume_sent and sender != self.id:
            # The member missed our RESUME: send it again.
            self._put_env(Kind.VIEW, sender, "view", st.run, epoch, view, iteration, st.resume_sent[epoch])
            return
        if epoch != st.view.epoch or view != st.view.digest:
            if epoch > st.view.epoch:
                # The sender noticed the departure first: keep its SYNC until this agent does.
                self._hold(Envelope(self.keys.swarm, Kind.VIEW, str(sender), 0, st.run, epoch, view,
                                    iteration, pack_map({"op": "sync", "iteration": iteration})))
                return
            raise Rejected("other-view", f"sync epoch {epoch} view {view}")
        if self._root_of(st.view.members) != self.id:
            raise Rejected("not-root", f"sync to {self.id}")
        if sender not in st.view.members:
            raise Rejected("not-member", str(sender))
        st.syncs[sender] = iteration
        if set(st.syncs) == set(st.view.members):
            resume = min(st.syncs.values())
            st.redone = max(st.syncs.values()) - resume
            body = pack_map({"op": "resume", "iteration": resume, "members": list(st.view.members)})
            st.resume_sent[st.view.epoch] = body
            for m in st.view.members:
                if m != self.id:
                    self._send_env(Kind.VIEW, m, "view", st, resume, body)
            self._resume(st, st.view.epoch, st.view.members, resume)

    def _on_resume(self, st: RunState, sender: int, epoch: int, members: tuple[int, ...], iteration: int) -> None:
        if epoch <= st.resumed_epoch:
            return  # a repeated RESUME
        if not set(members) <= set(st.view.members) or self.id not in members:
            raise Rejected("other-view", f"resume for {len(members)} members")
        if sender != self._root_of(members) or epoch != len(st.start_members) - len(members):
            raise Rejected("bad-resume", f"from {sender} epoch {epoch}")
        st.view = View(st.run, epoch, tuple(sorted(members)))
        st.isolated = False
        self._resume(st, epoch, st.view.members, iteration)

    def _resume(self, st: RunState, epoch: int, members: tuple[int, ...], iteration: int) -> None:
        st.resumed_epoch = epoch
        now = self.clock()
        self.report({"ev": "resume", "run": st.run, "epoch": epoch, "iteration": iteration,
                     "members": len(members), "detected": st.detect_wall or now, "t": now,
                     "redone": st.redone, "plan": st.core.selected if st.core is not None else -1})
        if st.core is not None:
            self._apply(st, st.core.handle(MembershipChanged(epoch, members, iteration, now, warm=st.warm)))
        self._replay()

    # --- effects --------------------------------------------------------------------------------

    def _apply(self, st: RunState, effects) -> None:
        vectors: dict[int, list] = {}  # a node's Downs to its children share one response array
        for eff in effects:
            if isinstance(eff, Send):
                msg = eff.message
                phase = "up" if isinstance(msg, Up) else "down"
                vec = vectors.get(id(msg.response))
                if vec is None:
                    vec = vectors[id(msg.response)] = wire.encode_vector(msg.response)
                self._put_env(Kind.EPOS, eff.to, phase, msg.run, msg.epoch, st.view.digest,
                              msg.iteration, wire.encode(msg, vector=vec))
            elif isinstance(eff, SetTimer):
                token = ("core", st.run, eff.key)
                self._timers.add(token)
                self._set_timer(token, eff.delay)
            elif isinstance(eff, CancelTimer):
                token = ("core", st.run, eff.key)
                if token in self._timers:
                    self._timers.discard(token)
                    self._cancel_timer(token)
            elif isinstance(eff, PlanSelected):
                st.selected[eff.iteration] = eff.plan
            elif isinstance(eff, GlobalResponse):
                self._report_iteration(st, eff)
            elif isinstance(eff, Finished):
                self._finish(st, eff)
            elif isinstance(eff, Stalled):
                self.meter.reject("stalled")
                self.log.debug("stalled", key=str(eff.key), missing=eff.missing)
            elif isinstance(eff, CoreRejected):
                self.reject("core-rejected", eff.reason)

    def _report_iteration(self, st: RunState, g: GlobalResponse) -> None:
        cfg = st.config
        gc = global_cost(cfg.global_cost, g.response, self.data.goal)
        local, unfair = local_cost_sum(g.dsum, g.dsq, g.agents)
        self.report({"ev": "iteration", "run": st.run, "epoch": st.view.epoch, "iteration": g.iteration,
                     "global_cost": float(gc), "local_cost": local, "unfairness": unfair,
                     "agents": g.agents, "t": self.clock()})

    def _finish(self, st: RunState, eff: Finished) -> None:
        st.finished = True
        for token in [t for t in self._timers if t[1] == st.run]:
            self._timers.discard(token)
            self._cancel_timer(token)
        body = {
            "ev": "done", "run": st.run, "epoch": st.view.epoch, "digest": st.view.digest,
            "plan": eff.plan, "iterations": eff.iterations,
            "selected": {str(k): v for k, v in sorted(st.selected.items())},
            "meter": self.meter.snapshot(), "t": self.clock(),
            "wall_s": self.clock() - st.started_wall,
        }
        if st.core is not None and st.core.view.is_root:
            body["members"] = list(st.view.members)
        self.report(body)

    # --- output ---------------------------------------------------------------------------------

    def _send_env(self, kind: Kind, to: int, phase: str, st: RunState, iteration: int, body: bytes) -> None:
        self._put_env(kind, to, phase, st.run, st.view.epoch, st.view.digest, iteration, body)

    def _put_env(self, kind: Kind, to: int, phase: str, run: int, epoch: int, view: str,
                 iteration: int, body: bytes) -> None:
        env = Envelope(self.keys.swarm, kind, self.name, self.incarnation, run, epoch, view, iteration, body)
        payload = env.encode()
        key = self.keys.epos(str(to), phase)
        self.meter.sent(key, phase, iteration, len(payload))
        self._put(key, payload)

    def report(self, body: dict) -> None:
        body.setdefault("t", self.clock())
        body["agent"] = self.id
        body["incarnation"] = self.incarnation
        body["rejected"] = sum(self.meter.rejected.values())
        env = Envelope(self.keys.swarm, Kind.REPORT, self.name, self.incarnation,
                       self.state.run if self.state else -1, 0, "", -1, pack_map(body))
        self._put(self.keys.report(self.name), env.encode())

    def reject(self, reason: str, detail: str = "") -> None:
        self.meter.reject(reason)
        n = self._reject_logged.get(reason, 0) + 1
        self._reject_logged[reason] = n
        # Log every reason the first few times, then sparsely: a flood must not become a log flood.
        if n <= 3 or n % 1000 == 0:
            self.log.warning("rejected", reason=reason, detail=detail[:120], count=n)


def _phase_of_env(env: Envelope) -> str:
    if env.kind is Kind.VIEW:
        return "view"
    try:
        return "up" if isinstance(wire.decode(env.body), Up) else "down"
    except wire.WireError:
        return "other"
