"""The I-EPOS agent as a pure state machine: `agent.handle(event) -> list[effect]`.

It does no I/O and reads no clock: time arrives in events, randomness through the generator it
is given, and everything it wants done (send, arm a timer, report) comes back as effects. One
driver runs many cores over an in-memory bus (`engine.py`); another runs one per process over
Zenoh. The algorithm follows I-EPOS (`MultiObjectiveIEPOSAgent` with the multi-objective plan
selector), including its operation order, so a run with the reference's seed and tree selects
the reference's plans:

- bottom-up, once every child has reported: from the second iteration of a view on, try all 2^k
  keep/accept combinations of the children's new subtree responses against the predicted global
  response (G_prev − Σ children's previous responses + combination) and keep the best; then pick
  the own plan p minimising the objective on G_prev − own_prev − A_prev + A + p (the first
  iteration of a view has no global view: G_prev = own_prev = A_prev = 0);
- top-down: the root's subtree sum is the global response; each child gets it with one
  approve/reject flag, and a rejected subtree reverts to its previous selections.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dorl_runtime.epos.costs import GlobalCost, local_costs
from dorl_runtime.epos.decision import SparseDecider
from dorl_runtime.epos.kernels import (
    PlanBatch, Responses, StopRule, Weights, accept_children, accepted_children, children_objective,
    plan_objective, reservoir_argmin, subtree_response,
)
from dorl_runtime.epos.messages import (
    CancelTimer, Deliver, Down, Effect, Event, Finished, GlobalResponse, MembershipChanged, Message,
    Phase, PlanSelected, Rejected, Send, SetTimer, Stalled, Start, TimerFired, TimerKey, Up,
)
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, decision_model
from dorl_runtime.epos.rng import agent_rng
from dorl_runtime.epos.tree import TreeView, view_of

_MAX_BUFFERED = 256  # messages held for a later iteration or view before the oldest is dropped


class LocalProtocolError(RuntimeError):
    """The driver misused the core (an event out of order, an agent outside the membership)."""


class EposAgent:
    """One agent's I-EPOS state; see the module docstring."""

    def __init__(
        self,
        agent_id: int,
        plans: PlanSet,
        *,
        config: EposConfig,
        model: GlobalCost,
        members: Sequence[int],
        rng,
        alpha: float = 0.0,
        beta: float = 0.0,
        run: int = 0,
        epoch: int = 0,
    ) -> None:
        self.id = int(agent_id)
        self._plans = plans
        self._cfg = config
        self._model = model
        self._rng = rng
        self._batch = PlanBatch.single(plans, local_costs(config.local_cost, plans.costs), model)
        # integer arithmetic on sparse plans: the same decisions, incremental over the plans'
        # non-zeros (`decision.py`); None, or after a peer's vector it cannot take: the kernels
        self._fast = SparseDecider.build(plans, self._batch, model)
        self._weights = Weights.of([float(alpha)], [float(beta)])
        self.run = int(run)
        self.epoch = int(epoch)
        view = view_of(self.id, members, config.children)
        if view is None:
            raise LocalProtocolError(f"agent {self.id} is not in the membership {tuple(members)}")
        self.view: TreeView = view
        self.phase = Phase.IDLE
        self.iteration = 0
        self._timer: TimerKey | None = None
        self._buffer: list[Message] = []
        self._last_up: Up | None = None
        self._last_down: dict[int, Down] = {}
        self.selected = -1
        self._reset_view_state()

    # --- public -------------------------------------------------------------------------------

    def handle(self, event: Event) -> list[Effect]:
        out: list[Effect] = []
        if isinstance(event, Deliver):
            self._on_message(event.message, out)
        elif isinstance(event, TimerFired):
            self._on_timer(event.key, event.now, out)
        elif isinstance(event, MembershipChanged):
            self._on_view(event, out)
        elif isinstance(event, Start):
            if self.phase is not Phase.IDLE:
                raise LocalProtocolError(f"agent {self.id} started twice")
            self._begin_iteration(out)
        else:
            raise LocalProtocolError(f"unknown event {event!r}")
        return out

    @property
    def global_response(self) -> np.ndarray:
        """The last global response this agent received (zeros before the first)."""
        return self._global.vec

    # `iteration` (a plain attribute, part of the contract): the iteration in progress, or the
    # next one to begin. A view change should resume at the minimum of the survivors' values so
    # that nobody skips an iteration. `selected`: the plan chosen so far (-1 before any).

    @classmethod
    def for_agent(cls, agent_id: int, plans: PlanSet, *, config: EposConfig, goal, ids: Sequence[int],
                  members: Sequence[int] | None = None, all_sparse: bool | None = None, run: int = 0,
                  epoch: int = 0) -> EposAgent:
        """One agent's core built from its own data, exactly as the in-process engine builds it.

        `ids` are the run's agent ids in problem order (α and β per agent are indexed by them);
        `all_sparse` says whether every agent holds sparse plans (default: this agent's own
        kind), which with `config.arithmetic` decides the cost model all agents must share.
        """
        ids = tuple(int(i) for i in ids)
        alpha, beta = config.weights(len(ids))
        i = ids.index(int(agent_id))
        model = decision_model(config, goal, plans.dim, all_sparse=plans.sparse if all_sparse is None else all_sparse)
        return cls(agent_id, plans, config=config, model=model, members=ids if members is None else members,
                   rng=agent_rng(config.seed, agent_id), alpha=alpha[i], beta=beta[i], run=run, epoch=epoch)

    # --- state --------------------------------------------------------------------------------

    def _reset_view_state(self) -> None:
        """Forget everything learnt under the previous view (reference: `reset()`)."""
        dim, k = self._plans.dim, len(self.view.children)
        self._fresh = True  # the first iteration of a view: no global knowledge
        self._n = 0  # agents in the tree as this agent knows it: its subtree's, until the first top-down
        self._subtree = 0  # agents in this agent's subtree
        self._global = Responses(np.zeros(dim), np.zeros(2))  # the last global response and its local sums
        # a batch of one, as the shared kernels take it: the children's responses as held (1, k)
        # and their sum A (1,), each this iteration's and the previous one's
        self._held = self._prev_held = Responses(np.zeros((1, k, dim)), np.zeros((1, k, 2)))
        self._no_children = Responses.zeros(1, dim)  # a leaf's A; shared, since nobody writes to it
        self._agg = self._prev_agg = self._no_children
        self._approvals: list[bool] = []
        self._prev_sel = -1  # the zero plan, local cost 0
        self._warm = False
        self._inbox: dict[int, Up] = {}
        self._last_up = None
        self._last_down = {}
        self._stop = StopRule(self._cfg, self._model)

    def _roll(self) -> None:
        """What this iteration produced becomes 'previous' (reference: `initIteration()`)."""
        self._prev_sel = self.selected
        self._prev_held, self._prev_agg = self._held, self._agg
        self._agg = self._no_children  # until the children report
        self._approvals = []

    # --- iteration flow -----------------------------------------------------------------------

    def _begin_iteration(self, out: list[Effect]) -> None:
        if not self._fresh:
            self._roll()
        self._inbox = {}
        if self.view.is_leaf:
            self._go_up(out)
        else:
            self.phase = Phase.WAIT_UP
            self._arm(out)
            self._replay(out)

    def _go_up(self, out: list[Effect]) -> None:
        self._disarm(out)
        msgs = [self._inbox[c] for c in self.view.children]
        self._inbox = {}
        if self._fresh:
            self._subtree = self._n = 1 + sum(m.subtree_size for m in msgs)
        # G, then each child's response: what this decision reads from its peers
        rows = np.array([self._global.vec, *(m.response for m in msgs)]) if msgs else self._global.vec[None]
        if self._fast is not None and not self._fast.load(rows, self._prev_held):
            self._fast = None  # a vector the exact-integer arithmetic cannot take: the kernels, for good
        if msgs:
            self._choose_children(msgs, rows)
        if not (self._fresh and self._warm and self.selected >= 0):
            self._choose_plan()  # a warm view's first iteration re-sends the kept plans instead
        response, dsum, dsq = self._respond()
        if self.view.is_root:
            final = self._stop.is_final(self.iteration, response)
            down = Down(self.run, self.epoch, self.iteration, self.id, self._n, True, final, response, dsum, dsq)
            self._go_down(down, out)
            return
        up = Up(self.run, self.epoch, self.iteration, self.id, self._subtree, response, dsum, dsq)
        self._last_up = up
        out.append(Send(self.view.parent, up))
        self.phase = Phase.WAIT_DOWN
        self._arm(out)
        self._replay(out)

    def _choose_children(self, msgs: list[Up], rows: np.ndarray) -> None:
        new_local = np.array([(m.dsum, m.dsq) for m in msgs])
        fast = self._fast
        if fast is not None:
            prev = self._prev_held
            if self._fresh:
                choice = (1 << len(msgs)) - 1  # nothing held yet: every child's response is taken
            else:
                obj = fast.children(prev.local, new_local, self._global.local, float(self._n), self._weights)
                choice = reservoir_argmin(obj, self._rng)
            self._held, self._agg, self._approvals = fast.accept(choice, prev, rows, new_local)
            return
        new = Responses(rows[1:][None], new_local[None])
        if self._fresh:
            take = np.ones((1, len(msgs)), dtype=bool)
            prev = new  # nothing held yet: every child's response is taken
        else:
            prev = self._prev_held
            obj = children_objective(self._model, self._global, prev, new, np.array([float(self._n)]), self._weights)
            choice = reservoir_argmin(obj[0], self._rng)
            take = accepted_children(np.array([choice]), len(msgs))
        self._approvals = [bool(t) for t in take[0]]
        self._held, self._agg = accept_children(take, prev, new)

    def _choose_plan(self) -> None:
        if self._fast is not None:
            obj = self._fast.plan(self._prev_sel, self._global.local, self._prev_agg, self._agg, float(self._n),
                                  self._weights)
            self.selected = reservoir_argmin(obj, self._rng)
            return
        obj = plan_objective(self._model, self._batch, self._global, np.array([self._prev_sel]), self._prev_agg,
                             self._agg, np.array([float(self._n)]), self._weights)
        self.selected = reservoir_argmin(obj[0], self._rng)

    def _respond(self) -> tuple[np.ndarray, float, float]:
        """This subtree's response (A plus the chosen plan) with its local-cost sums."""
        if self._fast is not None:
            return self._fast.respond(self._agg, self.selected)
        sent = subtree_response(self._batch, np.array([self.selected]), self._agg)
        dsum, dsq = sent.local[0].tolist()
        return sent.vec[0], dsum, dsq

    def _go_down(self, msg: Down, out: list[Effect]) -> None:
        self._disarm(out)
        if not self.view.is_root:
            self._n = msg.agents
        self._global = Responses(msg.response, np.array([msg.dsum, msg.dsq]))
        if not msg.approved and self._prev_sel >= 0:
            self.selected = self._prev_sel
            self._held, self._agg = self._prev_held, self._prev_agg
            self._approvals = [False] * len(self._approvals)
        for child, ok in zip(self.view.children, self._approvals):
            down = Down(self.run, self.epoch, self.iteration, self.id, self._n, ok, msg.final,
                        msg.response, msg.dsum, msg.dsq)
            self._last_down[child] = down
            out.append(Send(child, down))
        out.append(PlanSelected(self.id, self.iteration, self.selected))
        if self.view.is_root:
            out.append(GlobalResponse(self.iteration, msg.response, msg.dsum, msg.dsq, self._n))
        self.iteration += 1
        self._fresh = self._warm = False
        if msg.final or self.iteration >= self._cfg.iterations:
            self.phase = Phase.DONE
            out.append(Finished(self.id, self.selected, self.iteration))
        else:
            self._begin_iteration(out)

    # --- messages, timers, views ---------------------------------------------------------------

    def _on_message(self, msg: Message, out: list[Effect]) -> None:
        if msg.run != self.run:
            out.append(Rejected(self.id, msg, f"run {msg.run}, expected {self.run}"))
            return
        if self.phase is Phase.DONE and isinstance(msg, Up) and msg.epoch == self.epoch:
            # a child that missed our last top-down message has no one else to ask: nothing is
            # waiting on its response here any more, so no timer of ours would resend it
            last = self._last_down.get(msg.sender)
            if last is not None and last.iteration == msg.iteration:
                out.append(Send(msg.sender, last))
            return
        if msg.epoch < self.epoch or self.phase in (Phase.DONE, Phase.LEFT):
            return  # stale: an older view's or a finished run's traffic
        if msg.epoch > self.epoch or msg.iteration > self.iteration or self.phase is Phase.IDLE:
            self._hold(msg, out)
            return
        if msg.iteration < self.iteration:
            return  # a resend or duplicate of something already handled
        if isinstance(msg, Up):
            if msg.sender not in self.view.children:
                out.append(Rejected(self.id, msg, f"agent {msg.sender} is not a child of {self.id}"))
            elif self.phase is Phase.WAIT_UP and msg.sender not in self._inbox:
                self._inbox[msg.sender] = msg
                if len(self._inbox) == len(self.view.children):
                    self._go_up(out)
        elif isinstance(msg, Down):
            if msg.sender != self.view.parent:
                out.append(Rejected(self.id, msg, f"agent {msg.sender} is not the parent of {self.id}"))
            elif self.phase is Phase.WAIT_DOWN:
                self._go_down(msg, out)

    def _hold(self, msg: Message, out: list[Effect]) -> None:
        self._buffer.append(msg)
        if len(self._buffer) > _MAX_BUFFERED:
            out.append(Rejected(self.id, self._buffer.pop(0), "too many messages ahead of this agent"))

    def _replay(self, out: list[Effect]) -> None:
        ready = [m for m in self._buffer if m.epoch == self.epoch and m.iteration == self.iteration]
        if not ready:
            return
        self._buffer = [m for m in self._buffer if m not in ready and m.epoch >= self.epoch]
        for m in ready:
            self._on_message(m, out)

    def _arm(self, out: list[Effect]) -> None:
        if self._cfg.timeout is None:
            return
        self._timer = TimerKey(self.epoch, self.iteration, self.phase)
        out.append(SetTimer(self._timer, self._cfg.timeout))

    def _disarm(self, out: list[Effect]) -> None:
        if self._timer is not None:
            out.append(CancelTimer(self._timer))
            self._timer = None

    def _on_timer(self, key: TimerKey, now: float, out: list[Effect]) -> None:
        if key != self._timer or self.phase is not key.phase:
            return  # a timer for a wait that is already over
        if self.phase is Phase.WAIT_UP:
            missing = tuple(c for c in self.view.children if c not in self._inbox)
            for c in missing:  # the child may have missed our last top-down message
                if c in self._last_down:
                    out.append(Send(c, self._last_down[c]))
        else:
            missing = (self.view.parent,)
            if self._last_up is not None:  # the parent may have missed our response
                out.append(Send(self.view.parent, self._last_up))
        out.append(Stalled(self.id, key, missing, now))
        out.append(SetTimer(key, self._cfg.timeout))

    def _on_view(self, ev: MembershipChanged, out: list[Effect]) -> None:
        if ev.epoch <= self.epoch or self.phase in (Phase.DONE, Phase.LEFT):
            return
        self._disarm(out)
        self.epoch = ev.epoch
        self._buffer = [m for m in self._buffer if m.epoch >= ev.epoch]
        view = view_of(self.id, ev.members, self._cfg.children)
        if view is None:
            self.phase = Phase.LEFT
            self._buffer = []
            return
        self.view = view
        self._reset_view_state()
        self._warm = ev.warm
        self.iteration = ev.iteration
        if self.phase is Phase.IDLE:
            return  # Start will begin the first iteration of this view
        if self.iteration >= self._cfg.iterations:
            self.phase = Phase.DONE
            out.append(Finished(self.id, self.selected, self.iteration))
            return
        self._begin_iteration(out)
