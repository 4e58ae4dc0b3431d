"""One agent's EPOS decision per iteration, as a drone's agent process makes it, before and now.

    python benchmarks/bench_decision.py            # every global cost, and rmse with β = 0.3
    python benchmarks/bench_decision.py --quick    # rmse only, fewer repeats

Plans as a drone's (and the I-EPOS files of `bench_epos_files.py`): 64 plans × 1 920 values an
agent, 0/1 with 6–12 ones, a 0/1 goal (30 % ones), 16 agents, k = 2, 40 iterations, the drones'
arithmetic (`auto`: integer). A run of the cores is recorded once; then one agent is replayed
alone, as its own process would run it: a fresh core gets the recorded messages in order, and
the time of each of its decisions is taken (`EposAgent._go_up`: the checks of its peers'
vectors, the children's combinations, its own plan, its response and the `Up` it sends), as
this thread's CPU time, the median over repeats × iterations. Two agents: a leaf, and an inner
node with two children (which also scores the 2² keep/accept combinations).

"before" is the code this change replaced, kept below (`BeforeAgent`: the shared kernels on a
batch of one, the array argmin and the array draws); "now" is `EposAgent` as it is. The two are
replayed alternately on the same recording, and must send the same bytes and select the same
plans in every iteration. The machine's load average is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from dorl_runtime.epos import wire
from dorl_runtime.epos.core import EposAgent
from dorl_runtime.epos.engine import CoreEngine
from dorl_runtime.epos.kernels import (
    Responses, accept_children, accepted_children, children_objective, plan_objective, subtree_response,
)
from dorl_runtime.epos.messages import Down, Phase, PlanSelected, Send, Up
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem
from dorl_runtime.epos.rng import _DOUBLE_UNIT, _JUMP_ADD, _JUMP_MULT, _MASK

PLANS, DIM, AGENTS = 64, 1920, 16
COSTS = ("rmse", "sqr", "var", "epos-rmse", "xcorr", "rss")


def drone_problem(agents: int = AGENTS, seed: int = 0) -> EposProblem:
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(agents):
        ones = [rng.choice(DIM, int(rng.integers(6, 13)), replace=False) for _ in range(PLANS)]
        sets.append(PlanSet.from_ones(ones, np.round(rng.random(PLANS), 4), DIM))
    goal = (rng.random(DIM) < 0.3).astype(np.float64)
    return EposProblem(plans=tuple(sets), goal=goal)


# --- the code before this change ------------------------------------------------------------------


def before_argmin(values: np.ndarray, rng) -> int:
    """`kernels.reservoir_argmin` as it was: array operations only."""
    v = np.where(np.isnan(values), np.inf, values)
    if not np.isfinite(v).any():
        raise ValueError("no candidate has a finite cost")
    runmin = np.minimum.accumulate(v)
    events = np.flatnonzero((v[1:] == runmin[:-1]) & np.isfinite(v[1:])) + 1
    best = float(runmin[-1])
    first = int(np.argmax(v == best))
    if events.size == 0:
        return first
    u = rng.random(events.size)
    at_min = v[events] == best
    ties = events[at_min]
    if ties.size == 0:
        return first
    counts = np.arange(2, ties.size + 2, dtype=np.float64)
    take = np.flatnonzero(u[at_min] <= 1.0 / counts)
    return int(ties[take[-1]]) if take.size else first


class BeforeDraws:
    """`JavaRandom.random` as it was (array draws however few), on the core's own generator."""

    def __init__(self, rng) -> None:
        self.rng = rng

    def random(self, n: int) -> np.ndarray:
        out = np.empty(n, dtype=np.float64)
        done = 0
        while done < n:
            m = min(n - done, 128)
            states = (_JUMP_MULT[: 2 * m] * np.uint64(self.rng._state) + _JUMP_ADD[: 2 * m]) & np.uint64(_MASK)
            hi = states[0::2] >> np.uint64(22)
            lo = states[1::2] >> np.uint64(21)
            out[done : done + m] = ((hi << np.uint64(27)) + lo).astype(np.float64) * _DOUBLE_UNIT
            self.rng._state = int(states[-1])
            done += m
        return out


class BeforeAgent(EposAgent):
    """The core's decision as it was: the shared kernels, a batch of one (copied from core.py)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._fast = None
        self._rng = BeforeDraws(self._rng)

    def _go_up(self, out) -> None:
        self._disarm(out)
        msgs = [self._inbox[c] for c in self.view.children]
        self._inbox = {}
        if self._fresh:
            self._subtree = self._n = 1 + sum(m.subtree_size for m in msgs)
        if msgs:
            self._choose_children_before(msgs)
        if not (self._fresh and self._warm and self.selected >= 0):
            self._choose_plan_before()
        sent = subtree_response(self._batch, np.array([self.selected]), self._agg)
        response, (dsum, dsq) = sent.vec[0], sent.local[0].tolist()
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

    def _choose_children_before(self, msgs) -> None:
        new = Responses(np.stack([m.response for m in msgs])[None], np.array([[(m.dsum, m.dsq) for m in msgs]]))
        if self._fresh:
            take = np.ones((1, len(msgs)), dtype=bool)
            prev = new
        else:
            prev = self._prev_held
            obj = children_objective(self._model, self._global, prev, new, np.array([float(self._n)]), self._weights)
            choice = before_argmin(obj[0], self._rng)
            take = accepted_children(np.array([choice]), len(msgs))
        self._approvals = [bool(t) for t in take[0]]
        self._held, self._agg = accept_children(take, prev, new)

    def _choose_plan_before(self) -> None:
        obj = plan_objective(self._model, self._batch, self._global, np.array([self._prev_sel]), self._prev_agg,
                             self._agg, np.array([float(self._n)]), self._weights)
        self.selected = before_argmin(obj[0], self._rng)


# --- recording and replay ---------------------------------------------------------------------------


def timed(cls):
    """`cls` with each decision's CPU time appended to `self.spent`."""

    class Timed(cls):
        def _go_up(self, out) -> None:
            t0 = time.thread_time()
            super()._go_up(out)
            self.spent.append(time.thread_time() - t0)

    return Timed


NOW, BEFORE = timed(EposAgent), timed(BeforeAgent)


def record(problem: EposProblem, config: EposConfig) -> tuple[CoreEngine, dict[int, list]]:
    """A run of the cores, and every event each agent handled, in order."""
    engine = CoreEngine(problem, config)
    events: dict[int, list] = {aid: [] for aid in engine.agents}
    for aid, agent in engine.agents.items():
        def handle(event, _agent=agent, _log=events[aid], _orig=agent.handle):
            _log.append(event)
            return _orig(event)
        agent.handle = handle
    engine.run()
    return engine, events


def replay(cls, problem: EposProblem, config: EposConfig, aid: int, events: list) -> tuple[list[float], list]:
    """A fresh core of agent `aid` fed its recorded events: (decision times, what it sent and chose)."""
    i = problem.ids.index(aid)
    agent = cls.for_agent(aid, problem.plans[i], config=config, goal=problem.goal, ids=problem.ids,
                          all_sparse=all(p.sparse for p in problem.plans))
    agent.spent = []
    said = []
    for ev in events:
        for eff in agent.handle(ev):
            if isinstance(eff, Send):
                said.append((eff.to, wire.encode(eff.message)))
            elif isinstance(eff, PlanSelected):
                said.append((eff.iteration, eff.plan))
    return agent.spent, said


def bench(cost: str, beta: float, repeats: int) -> None:
    problem = drone_problem()
    config = EposConfig(global_cost=cost, beta=beta, iterations=40)
    engine, events = record(problem, config)
    by_pos = {a.view.position: a for a in engine.agents.values()}
    picks = {"leaf": by_pos[len(by_pos) - 1].id, "inner (2 children)": by_pos[1].id}
    for kind, aid in picks.items():
        times = {"before": [], "now": []}
        said = {}
        for _ in range(repeats):
            for name, cls in (("before", BEFORE), ("now", NOW)):
                spent, out = replay(cls, problem, config, aid, events[aid])
                times[name] += spent
                said.setdefault(name, out)
        same = said["before"] == said["now"]
        b, n = statistics.median(times["before"]), statistics.median(times["now"])
        print(f"{cost:9s} β={beta:<4} {kind:19s} before {b * 1e3:6.3f} ms   now {n * 1e3:6.3f} ms   "
              f"{b / n:5.1f}×   same messages and plans: {same}   ({len(times['now'])} decisions)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="rmse only, 3 repeats")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"{AGENTS} agents × {PLANS} plans × {DIM} dims, 40 iterations, CPU time per decision (median)")
    if args.quick:
        bench("rmse", 0.0, 3)
        return
    for cost in COSTS:
        bench(cost, 0.0, args.repeats)
    bench("rmse", 0.3, args.repeats)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
