"""The cores' incremental decision (`epos/decision.py`) selects what the shared kernels select.

Compared with a core forced onto the kernels (the code path before the decider) on random sparse
0/1, integer-count, signed-integer and dense plans, every global cost, with and without α and β,
k = 1–5 (k > 3 scores the combinations in arrays); and step by step against the kernels
themselves on random states: the same objective to the bit, or, where the decider returns a
key instead, the same order and the same exact ties.
"""

import dataclasses

import numpy as np
import pytest

from dorl_runtime.epos import engine as engine_mod
from dorl_runtime.epos import wire
from dorl_runtime.epos.core import EposAgent
from dorl_runtime.epos.costs import GLOBAL_COSTS, GlobalCost
from dorl_runtime.epos.decision import SparseDecider
from dorl_runtime.epos.engine import CoreEngine, run_cores
from dorl_runtime.epos.kernels import (
    PlanBatch, Responses, Weights, _scan_argmin, _vector_argmin, children_objective, plan_objective,
    reservoir_argmin,
)
from dorl_runtime.epos.messages import PlanSelected, Send, Up
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem
from dorl_runtime.epos.rng import JavaRandom


class KernelAgent(EposAgent):
    """A core that decides with the shared kernels only: what every core did before the decider."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._fast = None


def _plans(rng, kind: str, n: int, dim: int) -> PlanSet:
    if kind == "dense":
        return PlanSet.from_dense(rng.normal(size=(n, dim)), np.round(rng.random(n), 2))
    if kind == "ones":  # the drones' kind: 0/1 with a few ones
        ones = [rng.choice(dim, int(rng.integers(1, max(2, dim // 4) + 1)), replace=False) for _ in range(n)]
        return PlanSet.from_ones(ones, np.round(rng.random(n), 2), dim)
    values = np.zeros((n, dim))
    for row in values:
        nz = rng.choice(dim, int(rng.integers(1, max(1, dim // 4) + 1)), replace=False)  # sparse enough
        row[nz] = rng.integers(1, 4, nz.size) if kind == "counts" else rng.choice([-2, -1, 1, 3], nz.size)
    values[0, values[0] != 0] = 2 if kind == "counts" else -1  # never all ones
    ps = PlanSet.from_dense_auto(values, np.round(rng.random(n), 2))
    assert ps.sparse and not ps.unit
    return ps


def _problem(kind: str, agents: int, plans: int, dim: int, seed: int) -> EposProblem:
    rng = np.random.default_rng(seed)
    sets = tuple(_plans(rng, kind, int(rng.integers(1, plans + 1)), dim) for _ in range(agents))
    goal = rng.normal(0, 2, dim) if kind == "dense" else rng.integers(0, 3, dim).astype(np.float64)
    return EposProblem(plans=sets, goal=goal, ids=tuple(range(2, 2 + 3 * agents, 3)))


CASES = [(kind, cost, seed) for kind in ("ones", "counts", "signed", "dense") for cost in GLOBAL_COSTS
         for seed in range(2)]


@pytest.mark.parametrize("kind,cost,seed", CASES, ids=lambda v: str(v))
def test_cores_select_what_the_kernels_select(kind, cost, seed, monkeypatch):
    rng = np.random.default_rng(100 + seed)
    problem = _problem(kind, int(rng.integers(2, 24)), 8, int(rng.integers(6, 50)), seed)
    weights = [dict(), dict(beta=0.3), dict(alpha=0.2, beta=tuple(np.round(rng.uniform(0, 0.5, 40), 2)))]
    for i, w in enumerate(weights):
        if "beta" in w and isinstance(w["beta"], tuple):
            w["beta"] = w["beta"][: problem.agents]
        config = EposConfig(global_cost=cost, local_cost=("disc", "index", "pref")[i], children=1 + (seed + i) % 5,
                            iterations=12, seed=seed, **w)
        now = CoreEngine(problem, config)
        assert all((a._fast is not None) == (kind != "dense") for a in now.agents.values())
        got = now.run()
        with monkeypatch.context() as m:
            m.setattr(engine_mod, "EposAgent", KernelAgent)
            want = run_cores(problem, config)
        assert got.selected == want.selected, (kind, cost, w)
        assert got.global_cost == want.global_cost and got.local_cost == want.local_cost
        assert got.unfairness == want.unfairness and got.bytes == want.bytes


@pytest.mark.parametrize("cost", ["rmse", "var"])
def test_wide_trees_select_what_the_kernels_select(cost, monkeypatch):
    # 9 children: 512 combinations, scored in arrays
    problem = _problem("counts", 30, 5, 16, 4)
    config = EposConfig(global_cost=cost, children=9, iterations=10, beta=0.1 if cost == "var" else 0.0)
    got = run_cores(problem, config)
    monkeypatch.setattr(engine_mod, "EposAgent", KernelAgent)
    want = run_cores(problem, config)
    assert got.selected == want.selected and got.global_cost == want.global_cost and got.bytes == want.bytes


def test_the_drones_arithmetic_is_what_takes_the_decider():
    problem = _problem("ones", 5, 6, 20, 0)
    reference = dataclasses.replace(EposConfig(), arithmetic="reference")
    assert all(a._fast is None for a in CoreEngine(problem, reference).agents.values())
    assert all(a._fast is not None for a in CoreEngine(problem, EposConfig()).agents.values())


# --- step by step against the kernels --------------------------------------------------------------


def _same_choices(want: np.ndarray, got) -> None:
    """`got` is `want` to the bit, or has its order and exact ties (then argmin draws the same)."""
    got = np.asarray(got, dtype=np.float64)
    if np.array_equal(want, got):
        return
    sign = lambda v: np.sign(v[:, None] - v[None, :])  # noqa: E731
    assert np.array_equal(sign(want), sign(got)), (want, got)


def _state(rng, ps: PlanSet, k: int, dim: int, scale: int):
    G = rng.integers(0, scale, dim).astype(np.float64)
    prev = rng.integers(0, scale, (1, k, dim)).astype(np.float64)
    new = rng.integers(0, scale, (k, dim)).astype(np.float64)
    if k:
        new[0] = prev[0, 0]  # an unchanged child: its combinations tie exactly
    loc = lambda *s: np.round(rng.random(s), 2)  # noqa: E731
    return G, Responses(prev, loc(1, k, 2)), new, loc(k, 2), loc(2)


@pytest.mark.parametrize("cost", GLOBAL_COSTS)
@pytest.mark.parametrize("kind", ["ones", "counts", "signed"])
def test_each_step_equals_its_kernel(cost, kind):
    rng = np.random.default_rng(7)
    for trial in range(30):
        dim, k = int(rng.integers(5, 40)), int(rng.integers(0, 6))
        ps = _plans(rng, kind, int(rng.integers(1, 12)), dim)
        goal = rng.integers(0, 3, dim).astype(np.float64)
        model = GlobalCost.build(cost, goal, dim, integral=True)
        local = np.round(rng.random(len(ps)), 2)
        batch = PlanBatch.single(ps, local, model)
        dec = SparseDecider.build(ps, batch, model)
        G, prev, new, new_local, G_local = _state(rng, ps, k, dim, 1 + trial % 4)
        n = float(rng.integers(1, 50))
        a, b = (0.0, 0.0) if trial % 3 == 0 else (float(rng.choice([0.0, 0.3])), 0.4)
        weights = Weights.of([a], [b])
        rows = np.concatenate([G[None], new])
        assert dec.load(rows, prev)
        Gr = Responses(G, G_local)
        choice = (1 << k) - 1
        if k:
            want = children_objective(model, Gr, prev, Responses(new[None], new_local[None]), np.array([n]), weights)
            _same_choices(want[0], dec.children(prev.local, new_local, G_local, n, weights))
            choice = int(rng.integers(0, 1 << k))
        held, agg, approvals = dec.accept(choice, prev, rows, new_local) if k else (prev, Responses.zeros(1, dim), [])
        take = np.array(approvals, dtype=bool)
        assert np.array_equal(held.vec[0], np.where(take[:, None], new, prev.vec[0]))
        assert np.array_equal(agg.vec[0], held.vec[0].sum(axis=0)) and agg.local.shape == (1, 2)
        prev_agg = Responses(prev.vec.sum(axis=1), np.round(rng.random((1, 2)), 2))
        if not k:
            agg = prev_agg  # a leaf's: one zero row, before and after
        prev_sel = int(rng.integers(-1, len(ps)))
        want = plan_objective(model, batch, Gr, np.array([prev_sel]), prev_agg, agg, np.array([n]), weights)
        _same_choices(want[0], dec.plan(prev_sel, G_local, prev_agg, agg, n, weights))
        sel = int(rng.integers(0, len(ps)))
        vec, s, sq = dec.respond(agg, sel)
        assert np.array_equal(vec, agg.vec[0] + ps.vector(sel))
        assert [s, sq] == (agg.local[0] + batch.local[0, sel]).tolist()


def test_vectors_outside_the_exact_integers_are_refused():
    rng = np.random.default_rng(3)
    ps = _plans(rng, "ones", 6, 30)
    model = GlobalCost.build("rmse", rng.integers(0, 3, 30).astype(float), 30, integral=True)
    dec = SparseDecider.build(ps, PlanBatch.single(ps, np.zeros(6), model), model)
    prev = Responses(np.zeros((1, 2, 30)), np.zeros((1, 2, 2)))
    ok = rng.integers(0, 5, (3, 30)).astype(float)
    assert dec.load(ok, prev)
    for bad in (0.5, np.nan, np.inf, -np.inf, 2.0**20, 1 + 2.0**-52):
        rows = ok.copy()
        rows[2, 7] = bad
        assert not dec.load(rows, prev), bad
    assert SparseDecider.build(ps, PlanBatch.single(ps, np.zeros(6), model),
                               GlobalCost.build("rmse", np.full(30, 2.0**16), 30, integral=True)) is None


def test_a_peer_sending_a_non_integer_response_turns_the_core_to_the_kernels():
    # GIVEN a recorded run, WHEN one child's response carries a fraction, THEN its parent's core
    # leaves the decider for good and still does exactly what a kernel-only core does
    problem = _problem("ones", 7, 6, 24, 1)
    config = EposConfig(iterations=10)
    engine = CoreEngine(problem, config)
    parent = next(a for a in engine.agents.values() if a.view.position == 1)
    seen = []
    orig = parent.handle
    parent.handle = lambda ev: (seen.append(ev), orig(ev))[1]
    engine.run()
    bent, done = [], False
    for ev in seen:
        msg = getattr(ev, "message", None)
        if isinstance(msg, Up) and msg.iteration == 4 and not done:
            v = np.array(msg.response)
            v[3] += 0.5
            ev = dataclasses.replace(ev, message=dataclasses.replace(msg, response=v))
            done = True
        bent.append(ev)
    outputs = []
    for cls in (EposAgent, KernelAgent):
        core = cls.for_agent(parent.id, problem.plans[problem.ids.index(parent.id)], config=config,
                             goal=problem.goal, ids=problem.ids, all_sparse=True)
        out = []
        for ev in bent:
            for eff in core.handle(ev):
                if isinstance(eff, Send):
                    out.append(wire.encode(eff.message))
                elif isinstance(eff, PlanSelected):
                    out.append((eff.iteration, eff.plan))
        outputs.append(out)
        if cls is EposAgent:
            assert core._fast is None
    assert done and outputs[0] == outputs[1]


# --- the argmin --------------------------------------------------------------------------------


class ArrayDraws:
    """A generator that only draws arrays (`random(n)`), as any `rng` may."""

    def __init__(self, seed: int) -> None:
        self.r = JavaRandom(seed)

    def random(self, n: int) -> np.ndarray:
        return self.r.random(n)


def test_the_scan_argmin_draws_and_picks_as_the_array_argmin():
    rng = np.random.default_rng(5)
    for trial in range(3000):
        n = int(rng.integers(1, 40))
        v = rng.integers(0, 1 + trial % 6, n).astype(np.float64)
        odd = rng.random(n)
        v[odd < 0.08] = np.inf
        v[odd > 0.95] = np.nan
        if trial % 50 == 0:
            v[int(rng.integers(0, n))] = -np.inf
        seed = int(rng.integers(0, 2**31))
        ref = JavaRandom(seed)
        try:
            want = _vector_argmin(v, ref)
        except ValueError:
            for r in (JavaRandom(seed), ArrayDraws(seed)):
                with pytest.raises(ValueError):
                    _scan_argmin(v.tolist(), r)
            continue
        for r, state in ((JavaRandom(seed), lambda r: r._state), (ArrayDraws(seed), lambda r: r.r._state)):
            assert _scan_argmin(v.tolist(), r) == want
            assert state(r) == ref._state  # as many draws
        assert reservoir_argmin(v, JavaRandom(seed)) == want == reservoir_argmin(v.tolist(), JavaRandom(seed))
