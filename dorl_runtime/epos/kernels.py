"""The arithmetic of one I-EPOS decision, batch-first: the one definition every EPOS path runs.

Each piece is written here once:

- `children_objective` → `accepted_children` → `accept_children`: an inner node scores the 2^k
  keep/accept combinations of its children's new subtree responses and keeps the best;
- `plan_objective` → `subtree_response`: every node then scores its own plans and sends its
  subtree's response up;
- `reservoir_argmin` (`reservoir_argmin_rows` for many agents at once): I-EPOS's argmin, ties
  broken by each agent's generator;
- `StopRule`: the root's call whether the iteration was the last.

Every function takes a leading batch axis of agents (an agent core passes a batch of one, the
fast path a whole depth of the tree) and reduces only trailing axes, so each agent's numbers are
the same bits whichever path computed them; this is what lets the fast path be proven equal to
the cores rather than merely close. `fast_sparse.py` re-associates the same sums for integer
problems (where every re-association is exact) and takes its local-cost arithmetic from here;
`decision.py` does the same for one agent core's decision.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dorl_runtime.epos.costs import GlobalCost, objective
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.rng import JavaRandomBank, next_double_from


def reservoir_argmin(values: np.ndarray | list[float], rng) -> int:
    """I-EPOS's argmin (`rng.random(n)` gives n uniform doubles, e.g. a `JavaRandom`): scan in order, keep the first minimum, and on the r-th tie with the
    current minimum draw u and switch to it when u ≤ 1/(r+1) (uniform among ties).

    Draws happen for ties with *every* running minimum, also ones later beaten, exactly as in the
    reference scan, so the generator's stream stays in step with it. Non-finite values never tie.
    An agent's few dozen candidates are scanned in plain Python (a third of the array version's
    cost); longer rows take the array version. Both draw and pick the same.
    """
    if isinstance(values, list):
        return _scan_argmin(values, rng)
    if values.size <= _LIST_SCAN:
        return _scan_argmin(values.tolist(), rng)
    return _vector_argmin(values, rng)


_LIST_SCAN = 256  # up to this many candidates the plain scan beats a dozen array operations
_INF = float("inf")


def _scan_argmin(row: list[float], rng) -> int:
    """`reservoir_argmin` of a list: the reference's scan itself. With a generator that draws one
    double at a time (`JavaRandom.next_double`) each tie draws as the scan meets it; with any
    other, one pass counts the ties and a second replays the scan on that many draws."""
    draw = getattr(rng, "next_double", None)
    if draw is None:
        ties = 0
        best = _INF
        for c in row:
            if c < best:
                best = c
            elif c == best and -_INF < c < _INF:  # NaN compares False; ±inf never ties
                ties += 1
        u = iter(rng.random(ties).tolist() if ties else ())
        draw = u.__next__
    best, pick, n_opt = _INF, -1, 0
    for i, c in enumerate(row):
        if c < best:
            best, pick, n_opt = c, i, 1
        elif c == best and -_INF < c < _INF:
            n_opt += 1
            if draw() <= 1.0 / n_opt:
                pick = i
    if not -_INF < best < _INF and not any(-_INF < c < _INF for c in row):
        raise ValueError("no candidate has a finite cost")  # (no finite value: nothing was drawn)
    return pick


def _vector_argmin(values: np.ndarray, rng) -> int:
    """`reservoir_argmin` in array operations."""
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


_THRESHOLDS = 1.0 / np.arange(2, 4098, dtype=np.float64)  # 1/numOpt for the r-th tie, r = 1, 2, ...


def reservoir_argmin_rows(values: np.ndarray, bank: JavaRandomBank, rows: np.ndarray) -> np.ndarray:
    """`reservoir_argmin` of every row at once; row b draws from agent rows[b] of the bank.

    Same draws, same choices as the scalar version with that agent's generator; rows without
    ties leave their generator untouched. Rows must hold no NaN and a finite first value
    (padding, +inf, goes at the end) — true of every objective the kernels produce. Written with
    array methods rather than numpy's Python-level helpers: this runs a few hundred times a run.
    """
    runmin = np.minimum.accumulate(values, axis=1)
    # the scan acts only where a candidate is at or below the running minimum (it sets a new
    # minimum or ties with it); everything else it passes over, drawing nothing
    hit_rows, hit_cols = (values == runmin).nonzero()
    if hit_rows.size <= _SCAN_CUTOFF:
        return _hits_scan(hit_rows, hit_cols, values[hit_rows, hit_cols], values.shape[0], bank, rows)
    best = runmin[:, -1:]
    out = (values == best).argmax(axis=1)  # the first minimum
    events = values[:, 1:] == runmin[:, :-1]
    n_events = _count(events, axis=1)
    tied = n_events.nonzero()[0]
    if tied.size == 0:
        return out
    if tied.size < values.shape[0]:
        values, events, best, n_events = values[tied], events[tied], best[tied], n_events[tied]
    u = bank.draws(rows[tied], n_events)
    at_min = events & (values[:, 1:] == best)
    if not at_min.any():
        return out  # the draws were for ties that a lower cost later beat
    if values.shape[1] - 1 > _THRESHOLDS.size:
        return _rows_slow(values, events, at_min, u, out, tied)
    # the r-th tie with the final minimum consumed draw #(events so far) and switches if u ≤ 1/(r+1)
    draw_of = events.cumsum(axis=1)
    draw_of -= 1
    np.maximum(draw_of, 0, out=draw_of)
    u_event = u[np.arange(tied.size)[:, None], draw_of]
    rank = at_min.cumsum(axis=1)
    rank -= 1
    np.maximum(rank, 0, out=rank)
    switch = at_min & (u_event <= _THRESHOLDS[rank])
    last = switch.shape[1] - switch[:, ::-1].argmax(axis=1)  # index in values of the last switch
    out[tied] = np.where(_any(switch, axis=1), last, out[tied])
    return out


# the ufunc reductions themselves: ndarray.sum/.any go through a Python-level wrapper first
_count = np.add.reduce
_any = np.logical_or.reduce
_SCAN_CUTOFF = 256  # up to this many setters and ties in all, a plain scan of them beats ~40 array operations


def _hits_scan(hit_rows: np.ndarray, hit_cols: np.ndarray, hit_vals: np.ndarray, count: int, bank: JavaRandomBank,
               rows: np.ndarray) -> np.ndarray:
    """The reference's scan itself, over each row's setters and ties (in row order, then column
    order: what `nonzero` gives), drawing straight from the bank's LCG states. Every row has
    one, its first candidate (finite, so at its running minimum)."""
    out = np.empty(count, dtype=np.int64)
    if count == 0:
        return out
    state = bank.state
    agents = rows.tolist()
    inf = float("inf")
    row, best, pick, n_opt, s = -1, inf, -1, 0, None
    for r, i, c in zip(hit_rows.tolist(), hit_cols.tolist(), hit_vals.tolist()):
        if r != row:
            if row >= 0:
                out[row] = pick
                if s is not None:
                    state[agents[row]] = s
            row, best, pick, n_opt, s = r, inf, -1, 0, None
        if c < best:
            best, pick, n_opt = c, i, 1
        elif c == best and c != inf:
            n_opt += 1
            if s is None:
                s = int(state[agents[r]])
            s, u = next_double_from(s)
            if u <= 1.0 / n_opt:
                pick = i
    out[row] = pick
    if s is not None:
        state[agents[row]] = s
    return out


def _rows_slow(values, events, at_min, u, out, tied) -> np.ndarray:
    for r, b in enumerate(tied):
        ties = np.flatnonzero(at_min[r]) + 1
        draw_of = np.cumsum(events[r])[ties - 1] - 1
        ok = np.flatnonzero(u[r, draw_of] <= 1.0 / np.arange(2, ties.size + 2))
        if ok.size:
            out[b] = ties[ok[-1]]
    return out


# --- the decision step --------------------------------------------------------------------------


class Responses(NamedTuple):
    """Subtree (or global) responses with their local-cost sums, as they travel in messages.

    `vec` is Σ plans (…, D); `local` (…, 2) holds Σ local cost and Σ local cost², which the
    unfairness needs, side by side so that one array operation serves both. A tuple, not a
    dataclass: an agent core builds several per decision.
    """

    vec: np.ndarray
    local: np.ndarray

    @classmethod
    def zeros(cls, count: int, dim: int) -> Responses:
        return cls(np.zeros((count, dim)), np.zeros((count, 2)))

    def rows(self, index) -> Responses:
        return Responses(self.vec[index], self.local[index])

    def put(self, index, values: Responses) -> None:
        self.vec[index], self.local[index] = values.vec, values.local

    def copy(self) -> Responses:
        return Responses(self.vec.copy(), self.local.copy())


class Weights(NamedTuple):
    """α and β of a batch of agents as (B, 1) columns, and what the objective may skip: with
    every α 0 the unfairness term, with every weight 0 the local costs altogether."""

    alpha: np.ndarray
    beta: np.ndarray
    any_alpha: bool
    any_weight: bool

    @classmethod
    def of(cls, alpha, beta) -> Weights:
        alpha, beta = np.asarray(alpha, dtype=np.float64), np.asarray(beta, dtype=np.float64)
        any_alpha = bool(np.any(alpha > 0))
        return cls(alpha[:, None], beta[:, None], any_alpha, any_alpha or bool(np.any(beta > 0)))


def weigh(g: np.ndarray, local: np.ndarray, n: np.ndarray, weights: Weights) -> np.ndarray:
    """The agents' objective from global costs `g` (B, M) and the local sums (B, M, 2) they come
    with; `n` (B,) agents in the tree. Exactly `costs.objective`, which with every weight 0 is `g`."""
    if not weights.any_weight:
        return g
    return objective(g, local[..., 0], local[..., 1], n[:, None], weights.alpha, weights.beta,
                     any_alpha=weights.any_alpha)


@functools.cache
def combination_bits(k: int) -> np.ndarray:
    """(2^k, k) bools: combination i takes child j's new response when bit j of i is set."""
    i = np.arange(1 << k)
    bits = ((i[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)
    bits.setflags(write=False)  # one shared table per k
    return bits


def valid_combinations(n_children: np.ndarray, k: int) -> np.ndarray:
    """(B, 2^k): False where a combination accepts a child slot the node does not fill."""
    return np.arange(1 << k)[None, :] < (1 << n_children)[:, None]


def combination_local_sums(total: np.ndarray, prev: np.ndarray, new: np.ndarray) -> np.ndarray:
    """The tree's (Σ local cost, Σ local cost²) under each combination of the children's new and
    previous sums (`new`, `prev`: (B, k, 2)): the global sums `total` (2,) minus every previous,
    plus the combination, children in order as the reference adds them. (B, 2^k, 2)."""
    b, k, _ = prev.shape
    bits = combination_bits(k)
    others = np.empty((b, 2))
    others[:] = total
    combo = np.zeros((b, bits.shape[0], 2))
    for j in range(k):
        others -= prev[:, j]
        combo += np.where(bits[None, :, j, None], new[:, None, j], prev[:, None, j])
    return others[:, None] + combo


def children_objective(model: GlobalCost, G: Responses, prev: Responses, new: Responses, n: np.ndarray,
                       weights: Weights) -> np.ndarray:
    """Objective of each of the 2^k accept/keep combinations of the children: (B, 2^k).

    `prev` and `new` hold each child's previous and new subtree response, (B, k, D); the
    predicted global response of a combination is G_prev − Σ previous + Σ combination.
    """
    b, k, dim = prev.vec.shape
    bits = combination_bits(k)
    others = np.empty((b, dim))
    others[:] = G.vec
    for j in range(k):  # children in order, as the reference subtracts and adds them
        others -= prev.vec[:, j]
    combo = np.zeros((b, bits.shape[0], dim))
    for j in range(k):
        combo += np.where(bits[None, :, j, None], new.vec[:, None, j, :], prev.vec[:, None, j, :])
    g = model(others[:, None, :] + combo)
    if not weights.any_weight:  # skip the local sums nobody weighs
        return g
    return weigh(g, combination_local_sums(G.local, prev.local, new.local), n, weights)


def accepted_children(choice: np.ndarray, k: int, has_child: np.ndarray | None = None) -> np.ndarray:
    """(B, k) flags: the children whose new response combination `choice` (B,) accepts, among
    the slots `has_child` marks (default: all k)."""
    take = combination_bits(k)[choice]
    return take if has_child is None else take & has_child


def accept_children(take: np.ndarray, prev: Responses, new: Responses) -> tuple[Responses, Responses]:
    """Each child's response as its parent now holds it (new where accepted), and their sum A."""
    keep_new = take[:, :, None]
    held = Responses(np.where(keep_new, new.vec, prev.vec), np.where(keep_new, new.local, prev.local))
    b, k, dim = held.vec.shape
    vec, local = np.zeros((b, dim)), np.zeros((b, 2))
    for j in range(k):  # children in order; a missing child's zero row adds exactly 0.0
        vec += held.vec[:, j]
        local += held.local[:, j]
    return held, Responses(vec, local)


def plan_local_sums(batch: PlanBatch, prev_sel: np.ndarray, total: np.ndarray, prev_local: np.ndarray,
                    local: np.ndarray) -> np.ndarray:
    """The tree's (Σ local cost, Σ local cost²) with each own plan in place of the previous one:
    the global sums `total` (2,) − the previous subtree's (`prev_local`, (B, 2)) + the
    children's now held (`local`) − the previous plan's + the plan's; (B, L, 2)."""
    cur = total - prev_local
    cur += local
    cur -= batch.local_of(prev_sel)
    return cur[:, None, :] + batch.local


def plan_objective(model: GlobalCost, batch: PlanBatch, G: Responses, prev_sel: np.ndarray, prev_agg: Responses,
                   agg: Responses, n: np.ndarray, weights: Weights) -> np.ndarray:
    """Objective of each own plan p on x = G_prev − own_prev − A_prev + A + p: (B, L), +inf on padding.

    `prev_sel` is each agent's previous plan (−1: none), `prev_agg` and `agg` the sums of its
    children's responses as held before and after this iteration's accept step.
    """
    base = np.empty(agg.vec.shape)
    base[:] = G.vec  # (np.broadcast_to(...).copy() costs 4× more for a batch of one)
    batch.add_selected(base, prev_sel, -1.0)
    base -= prev_agg.vec
    base += agg.vec
    out = plan_global_costs(model, base, batch)
    if weights.any_weight:  # else skip the local sums nobody weighs
        out = weigh(out, plan_local_sums(batch, prev_sel, G.local, prev_agg.local, agg.local), n, weights)
    if batch.valid is not None:
        out = np.where(batch.valid, out, np.inf)
    return out


def subtree_response(batch: PlanBatch, chosen: np.ndarray, agg: Responses) -> Responses:
    """What each agent sends up: A plus its chosen plan, with the local-cost sums."""
    vec = agg.vec.copy()
    batch.add_selected(vec, chosen)
    return Responses(vec, agg.local + batch.local[batch.rows, chosen])


class StopRule:
    """The root's call whether an iteration is the last: the configured count, or the global cost
    unchanged for `converge_after` iterations in a row."""

    def __init__(self, config: EposConfig, model: GlobalCost) -> None:
        self._iterations, self._after, self._model = config.iterations, config.converge_after, model
        self._last_cost: float | None = None
        self._unchanged = 0

    def is_final(self, iteration: int, response: np.ndarray) -> bool:
        if iteration + 1 >= self._iterations:
            return True
        if self._after is None:
            return False
        cost = float(self._model(response))
        self._unchanged = self._unchanged + 1 if cost == self._last_cost else 0
        self._last_cost = cost
        return self._unchanged >= self._after


# --- plans laid out for batched scoring ---------------------------------------------------------


def _with_squares(local: np.ndarray) -> np.ndarray:
    """(L, 2): each plan's local cost c beside c², the terms a plan adds to `Responses.local`."""
    return np.stack([local, local * local], axis=-1)


@dataclass(frozen=True, slots=True)
class PlanBatch:
    """Plans of B agents laid out for one batched scoring; padding slots score +inf."""

    dim: int
    local: np.ndarray  # (B, L, 2) each plan's local cost c and c², as `Responses.local` sums them
    s1: np.ndarray  # (B, L) Σp
    s2: np.ndarray  # (B, L) Σp²
    sw: np.ndarray  # (B, L) Σw·p
    valid: np.ndarray | None  # (B, L) False on padding; None when nothing is padded
    flat_idx: np.ndarray | None = None  # (B, L, K) indices into base_ext.ravel(), sparse only
    val: np.ndarray | None = None  # (B, L, K), None when every value is 1
    dense: np.ndarray | None = None  # (B, L, D), dense only
    dense_t: np.ndarray | None = None  # the same as (D, B, L), for scoring dims-first
    source: PlanSet | None = None  # a batch of one's own plan set (see `add_selected`)
    rows: np.ndarray = field(init=False, repr=False)  # 0 … B−1, for picking one plan per agent

    def __post_init__(self) -> None:
        object.__setattr__(self, "rows", np.arange(self.local.shape[0]))

    @classmethod
    def build(cls, plan_sets: Sequence[PlanSet], locals_: Sequence[np.ndarray], model: GlobalCost) -> PlanBatch:
        b = len(plan_sets)
        dim = plan_sets[0].dim
        lmax = max(len(p) for p in plan_sets)
        padded = any(len(p) != lmax for p in plan_sets)
        local = np.zeros((b, lmax, 2))
        s1, s2, sw = np.zeros((b, lmax)), np.zeros((b, lmax)), np.zeros((b, lmax))
        valid = np.zeros((b, lmax), dtype=bool)
        for r, (ps, lc) in enumerate(zip(plan_sets, locals_)):
            c1, c2, cw = ps.constants(model)
            size = len(ps)
            local[r, :size], s1[r, :size], s2[r, :size], sw[r, :size] = _with_squares(lc), c1, c2, cw
            valid[r, :size] = True
        if model.integral and all(p.sparse for p in plan_sets):
            kmax = max(p.idx.shape[1] for p in plan_sets)
            idx = np.full((b, lmax, kmax), dim, dtype=np.int64)
            val = np.zeros((b, lmax, kmax))
            for r, ps in enumerate(plan_sets):
                idx[r, : len(ps), : ps.idx.shape[1]] = ps.idx
                val[r, : len(ps), : ps.idx.shape[1]] = ps.val
            flat = idx + (np.arange(b) * (dim + 1))[:, None, None]
            unit = all(p.unit for p in plan_sets)
            return cls(dim, local, s1, s2, sw, valid if padded else None, flat, None if unit else val)
        if model.integral and any(p.sparse for p in plan_sets):
            raise ValueError("a batch must be all sparse or all dense plans")
        dense = np.zeros((b, lmax, dim))
        for r, ps in enumerate(plan_sets):
            dense[r, : len(ps)] = ps.as_dense()
        return cls(dim, local, s1, s2, sw, valid if padded else None, dense=dense,
                   dense_t=np.ascontiguousarray(dense.transpose(2, 0, 1)))

    @classmethod
    def single(cls, ps: PlanSet, local: np.ndarray, model: GlobalCost) -> PlanBatch:
        """A batch of one, sharing the plan set's arrays (what an agent core uses).

        Sparse plans are scored sparsely only under integer arithmetic; under the reference's,
        they are scored as the dense plans they stand for, so storage never changes a decision.
        """
        c1, c2, cw = ps.constants(model)
        if ps.sparse and model.integral:
            return cls(ps.dim, _with_squares(local)[None], c1[None], c2[None], cw[None], None,
                       ps.idx[None], None if ps.unit else ps.val[None], source=ps)
        return cls(ps.dim, _with_squares(local)[None], c1[None], c2[None], cw[None], None,
                   dense=ps.as_dense()[None], dense_t=ps.as_dense_t(), source=ps)

    def add_selected(self, target: np.ndarray, sel: np.ndarray, sign: float = 1.0) -> None:
        """target[b] += sign·(plan sel[b] of agent b), in place; rows with sel < 0 are left alone.

        A batch of one (an agent core, a few thousand calls a run) adds through its plan set,
        touching only the plan's non-zeros: a third of the batched scatter's cost. Both give the
        same bits: they differ only by adding 0.0 where the plan is 0.
        """
        if self.source is not None:
            if sel[0] >= 0:
                self.source.add_to(target[0], int(sel[0]), sign)
            return
        rows = (sel >= 0).nonzero()[0]
        if rows.size == 0:
            return
        if self.dense is not None:
            chosen = self.dense[rows, sel[rows]]
            if sign > 0:
                target[rows] += chosen
            else:
                target[rows] -= chosen
            return
        ext = np.zeros((target.shape[0], self.dim + 1))
        ext[:, : self.dim] = target
        flat = self.flat_idx[rows, sel[rows]]
        val = 1.0 if self.val is None else self.val[rows, sel[rows]]
        if sign > 0:
            ext.ravel()[flat] += val
        else:
            ext.ravel()[flat] -= val
        target[:] = ext[:, : self.dim]

    def local_of(self, sel: np.ndarray) -> np.ndarray:
        """(c, c²) of plan sel[b] of agent b, (B, 2); 0 where sel < 0 (no plan yet)."""
        picked = self.local[self.rows, sel]  # sel = −1 reads the last plan: zeroed here
        return np.where(sel[:, None] >= 0, picked, 0.0)

    def dots(self, base: np.ndarray) -> np.ndarray:
        """Σ base·p for every sparse plan: (B, L)."""
        ext = np.zeros((base.shape[0], self.dim + 1))
        ext[:, : self.dim] = base
        gathered = ext.ravel()[self.flat_idx]
        return gathered.sum(axis=-1) if self.val is None else (gathered * self.val).sum(axis=-1)


def plan_global_costs(model: GlobalCost, base: np.ndarray, plans: PlanBatch) -> np.ndarray:
    """Global cost of x = base + p for every own plan p: (B, L), padding included.

    Dense plans are scored on the full responses in the reference's arithmetic; sparse ones from
    moments (exact for their integer values), touching only each plan's non-zeros.
    """
    if plans.dense_t is not None and not model.integral:
        # x laid out dims-first, (D, B, L): the reference's left-to-right sums become plain
        # row-after-row reductions, with no prefix-sum array
        return model.direct(base.T[:, :, None] + plans.dense_t, axis=0)
    if plans.dense is not None:
        return model(base[:, None, :] + plans.dense)
    b1, b2, bw = model.moments(base)
    dots = plans.dots(base)
    return model.from_moments(b1[:, None] + plans.s1, b2[:, None] + 2.0 * dots + plans.s2, bw[:, None] + plans.sw)
