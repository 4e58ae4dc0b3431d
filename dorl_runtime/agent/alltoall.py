"""The all-to-all comparison mode: every agent shares its selected plan with every other agent.

This is how coordination methods without a tree exchange information, run on the same runtime
so that the tree's saving is measured rather than claimed. Each iteration every agent publishes
its current plan on `share/<id>` (one put, delivered by the router to the U − 1 others), waits
for the others' plans of that iteration (bounded: a missing one keeps its last known plan), and
then picks the plan that minimises the global cost of (sum of the others' plans + own plan) —
a simultaneous best response. Iteration 0 starts from every agent's lowest-cost-to-goal plan
alone. The selection rule is deliberately simple; what is compared is the traffic: U·(U − 1)
plan deliveries per iteration against the tree's 2·(U − 1) aggregate messages. Individual plans
travel in this mode — that is the point of the comparison, and the reason the tree exists.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dorl_runtime.agent.envelope import Envelope, EnvelopeRejected, Kind, pack_map, unpack_map
from dorl_runtime.epos import wire
from dorl_runtime.epos.costs import global_cost
from dorl_runtime.epos.problem import EposConfig

if TYPE_CHECKING:
    from dorl_runtime.agent.runtime import AgentRuntime


@dataclass
class ShareState:
    run: int
    config: EposConfig
    members: tuple[int, ...]
    iteration: int = 0
    plan: int = 0
    last: dict[int, np.ndarray] = field(default_factory=dict)  # member → last plan vector
    got: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)  # iteration → member → plan
    selected: dict[int, int] = field(default_factory=dict)
    finished: bool = False
    started_wall: float = 0.0


class AllToAll:
    """Drives one all-to-all run for an `AgentRuntime` (which owns puts, timers and reports)."""

    def __init__(self, rt: AgentRuntime, run: int, config: EposConfig) -> None:
        self.rt = rt
        members = tuple(int(m) for m in rt.membership.members if m.isdigit())
        self.st = ShareState(run, config, members, started_wall=rt.clock())
        plans = rt.data.plans
        self._vectors = []
        for l in range(len(plans)):
            v = np.zeros(plans.dim)
            plans.add_to(v, l)
            self._vectors.append(v)

    def start(self) -> None:
        self.st.plan = self._best(np.zeros(self.rt.data.plans.dim))
        self._share()

    def _best(self, others: np.ndarray) -> int:
        cfg, goal = self.st.config, self.rt.data.goal
        costs = [global_cost(cfg.global_cost, others + v, goal) for v in self._vectors]
        return int(np.argmin(costs))  # first index on ties: deterministic without a generator

    def _share(self) -> None:
        st, rt = self.st, self.rt
        st.selected[st.iteration] = st.plan
        body = pack_map({"iteration": st.iteration, "plan": wire.encode_vector(self._vectors[st.plan])})
        env = Envelope(rt.keys.swarm, Kind.SHARE, rt.name, rt.incarnation, st.run, 0, "", st.iteration, body)
        payload = env.encode()
        key = rt.keys.share(rt.name)
        # One put, U − 1 deliveries: meter what the receivers get, as the tree's messages are.
        for _ in range(len(st.members) - 1):
            rt.meter.sent(key, "share", st.iteration, len(payload))
        rt.put(key, payload)
        rt.set_timer(("share", st.run, st.iteration), rt.epos_timeout_s)
        self._maybe_advance()

    def on_share(self, env: Envelope) -> None:
        st = self.st
        if env.run != st.run:
            raise EnvelopeRejected("stale-run" if env.run < st.run else "future-run", f"run {env.run}")
        if st.finished:
            raise EnvelopeRejected("run-finished", f"run {env.run}")
        if not env.sender.isdigit() or int(env.sender) not in st.members:
            raise EnvelopeRejected("not-member", env.sender[:20])
        if int(env.sender) == self.rt.id:
            return  # our own share, echoed by the share/* subscription
        body = unpack_map(env.body, {"iteration": int, "plan": list})
        if body["iteration"] < st.iteration:
            raise EnvelopeRejected("stale-iteration", f"{body['iteration']} < {st.iteration}")
        try:
            vec = wire.decode_vector(body["plan"])
        except wire.WireError as err:
            raise EnvelopeRejected("bad-body", str(err)[:80]) from None
        if vec.size != self.rt.data.plans.dim:
            raise EnvelopeRejected("bad-body", f"plan of {vec.size} values")
        st.got.setdefault(body["iteration"], {})[int(env.sender)] = vec
        self._maybe_advance()

    def on_timer(self, iteration: int) -> None:
        if iteration == self.st.iteration and not self.st.finished:
            self.rt.meter.reject("share-timeout")
            self._advance()

    def _maybe_advance(self) -> None:
        st = self.st
        have = st.got.get(st.iteration, {})
        if all(m in have for m in st.members if m != self.rt.id):
            self._advance()

    def _advance(self) -> None:
        st, rt = self.st, self.rt
        have = st.got.pop(st.iteration, {})
        st.last.update(have)
        others = np.zeros(rt.data.plans.dim)
        for m, v in st.last.items():
            if m != rt.id:
                others += v
        total = others + self._vectors[st.plan]
        if rt.id == min(st.members):  # one agent reports the iteration's global cost
            rt.report({"ev": "iteration", "run": st.run, "epoch": 0, "iteration": st.iteration,
                       "global_cost": float(global_cost(st.config.global_cost, total, rt.data.goal)),
                       "local_cost": 0.0, "unfairness": 0.0, "agents": len(st.members), "t": rt.clock()})
        rt.cancel_timer(("share", st.run, st.iteration))
        st.iteration += 1
        if st.iteration >= st.config.iterations:
            st.finished = True
            rt.report({"ev": "done", "run": st.run, "epoch": 0, "digest": "", "plan": st.plan,
                       "iterations": st.iteration, "members": list(st.members),
                       "selected": {str(k): v for k, v in sorted(st.selected.items())},
                       "meter": rt.meter.snapshot(), "wall_s": rt.clock() - st.started_wall})
            return
        st.plan = self._best(others)
        self._share()
