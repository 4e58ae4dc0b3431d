"""One tree run on one agent: its state, and carrying out what the EPOS core asks for.

A run starts with a core built exactly as the in-process engine builds it (`new_state`), at the
epoch of its members (`AgentRuntime.epoch_of`: every agent that starts with these members starts
in this view), and a `started` report (`begin`). From then on every batch of core effects goes through `apply`:
messages become enveloped puts on the receiver's key, timers become the driver's timers, each
global response the root computes becomes an `iteration` report, and `Finished` ends the run
with a `done` report that carries the selections and this agent's counters.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.agent.envelope import Kind
from dorl_runtime.agent.membership import View
from dorl_runtime.epos import wire
from dorl_runtime.epos.core import EposAgent
from dorl_runtime.epos.costs import global_cost, local_cost_sum
from dorl_runtime.epos.messages import (
    CancelTimer, Finished, GlobalResponse, PlanSelected, Rejected, Send, SetTimer, Stalled, Start, Up,
)
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig

if TYPE_CHECKING:
    from dorl_runtime.agent.runtime import AgentRuntime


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
    goal: np.ndarray | None = None  # the run's goal (the dataset's, or a flying drone's target)
    start_epoch: int = 0  # the epoch of the members it started with
    # The view the core is in (the start view, then each resumed one); `view` runs ahead of it
    # while a repair is agreed. A cut-off agent heals back towards it (view_agreement.py).
    resumed_view: View | None = None
    # Each member's liveliness incarnation when the run started: only that lifetime can be
    # taken back into the run's views after its lease lapsed (a restarted process cannot).
    incarnations: dict[int, int] = field(default_factory=dict)
    healing: bool = False  # `view` is a view re-formed after this agent was cut off, not resumed yet
    asked: dict[tuple[int, int], float] = field(default_factory=dict)  # (member, own epoch) → when asked
    offers: dict[str, int] = field(default_factory=dict)  # view digest → answers that named it
    plans: PlanSet | None = None  # what the run started with, to start it over (AgentRuntime.start_wider)
    all_sparse: bool | None = None

    @property
    def fresh(self) -> bool:
        """Still in the view it started in: no repair here since (others may have repaired into it)."""
        return self.view.epoch == self.start_epoch


class TreeRuns:
    """Runs the EPOS core of this agent's tree runs; the runtime owns the state and the outputs."""

    def __init__(self, runtime: AgentRuntime) -> None:
        self.rt = runtime

    def new_state(self, run: int, config: EposConfig, members: tuple[int, ...], *,
                  all_sparse: bool | None, warm: bool, plans: PlanSet, goal) -> RunState:
        rt = self.rt
        ids = rt.data.dataset_ids if rt.id in rt.data.dataset_ids else (rt.id,)
        # `all_sparse` is agreed for the run so that every agent decides with one cost model.
        epoch = rt.epoch_of(members)
        core = EposAgent.for_agent(
            rt.id, plans, config=config, goal=goal, ids=ids, members=members,
            all_sparse=all_sparse, run=run, epoch=epoch,
        )
        rt.meter.reset()
        rt.encoder.forget()
        view = View(run, epoch, members)
        incarnations = {m: rt.membership.incarnation(str(m)) for m in members if m != rt.id}
        incarnations[rt.id] = rt.incarnation
        return RunState(run, config, members, view, core, rt.clock(), warm=warm, goal=goal,
                        resumed_epoch=epoch, start_epoch=epoch, resumed_view=view, incarnations=incarnations,
                        plans=plans, all_sparse=all_sparse)

    def begin(self, st: RunState) -> None:
        """Report the run as started and hand the core its Start (the runtime's state is `st`)."""
        if self.rt.run_reports:
            self.rt.report({"ev": "started", "run": st.run, "members": len(st.start_members),
                            "digest": st.view.digest})
        self.apply(st, st.core.handle(Start(self.rt.clock())))

    def apply(self, st: RunState, effects) -> None:
        rt = self.rt
        vectors: dict[int, list] = {}  # a node's Downs to its children share one response array
        for eff in effects:
            if isinstance(eff, Send):
                msg = eff.message
                phase = "up" if isinstance(msg, Up) else "down"
                vec = vectors.get(id(msg.response))
                if vec is None:
                    # most responses of a settled tree are the last ones sent there again (one
                    # slot for the Downs: every child gets the same global response)
                    slot = ("up", eff.to) if phase == "up" else "down"
                    vec = vectors[id(msg.response)] = rt.encoder.vector(slot, msg.response)
                rt.put_env(Kind.EPOS, eff.to, phase, msg.run, msg.epoch, st.view.digest,
                           msg.iteration, wire.encode(msg, vector=vec))
            elif isinstance(eff, SetTimer):
                rt.set_timer(("core", st.run, eff.key), eff.delay)
            elif isinstance(eff, CancelTimer):
                rt.cancel_timer(("core", st.run, eff.key))
            elif isinstance(eff, PlanSelected):
                st.selected[eff.iteration] = eff.plan
            elif isinstance(eff, GlobalResponse):
                self._report_iteration(st, eff)
            elif isinstance(eff, Finished):
                self._finish(st, eff)
            elif isinstance(eff, Stalled):
                rt.meter.reject("stalled")
                rt.log.debug("stalled", key=str(eff.key), missing=eff.missing)
            elif isinstance(eff, Rejected):
                rt.reject("core-rejected", eff.reason)

    def _report_iteration(self, st: RunState, g: GlobalResponse) -> None:
        rt = self.rt
        if not rt.run_reports:
            return
        gc = global_cost(st.config.global_cost, g.response, st.goal)
        local, unfair = local_cost_sum(g.dsum, g.dsq, g.agents)
        rt.report({"ev": "iteration", "run": st.run, "epoch": st.view.epoch, "iteration": g.iteration,
                   "global_cost": float(gc), "local_cost": local, "unfairness": unfair,
                   "agents": g.agents, "t": rt.clock()})

    def _finish(self, st: RunState, eff: Finished) -> None:
        rt = self.rt
        st.finished = True
        rt.cancel_timers(run=st.run)
        body = {
            "ev": "done", "run": st.run, "epoch": st.view.epoch, "digest": st.view.digest,
            "plan": eff.plan, "iterations": eff.iterations,
            "selected": {str(k): v for k, v in sorted(st.selected.items())},
            "meter": rt.meter.snapshot(), "t": rt.clock(),
            "wall_s": rt.clock() - st.started_wall,
        }
        if st.core is not None and st.core.view.is_root:
            body["members"] = list(st.view.members)
        if rt.run_reports:
            rt.report(body)
        if rt.on_run_finished is not None:
            rt.on_run_finished(st, eff)
