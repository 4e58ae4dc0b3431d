"""The arithmetic of one I-EPOS decision, batch-first, shared by the agent cores and the fast path.

Every function takes a leading batch axis of agents (the cores pass a batch of one) and reduces
only trailing axes, so each agent's numbers are the same bits whichever path computed them; this
is what lets the fast path be proven equal to the cores rather than merely close.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dorl_runtime.epos.costs import GlobalCost, objective
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.rng import JavaRandomBank, next_double_from


def reservoir_argmin(values: np.ndarray, rng) -> int:
    """I-EPOS's argmin (`rng.random(n)` gives n uniform doubles, e.g. a `JavaRandom`): scan in order, keep the first minimum, and on the r-th tie with the
    current minimum draw u and switch to it when u ≤ 1/(r+1) (uniform among ties).

    Draws happen for ties with *every* running minimum, also ones later beaten, exactly as in the
    reference scan, so the generator's stream stays in step with it. Non-finite values never tie.
    """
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
    if values.size <= _SCAN_CUTOFF:
        return _rows_scan(values, bank, rows)
    runmin = np.minimum.accumulate(values, axis=1)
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
_SCAN_CUTOFF = 600  # below this many candidates in all, a plain scan beats ~40 array operations


def _rows_scan(values: np.ndarray, bank: JavaRandomBank, rows: np.ndarray) -> np.ndarray:
    """The reference's scan itself, row by row, drawing straight from the bank's LCG states."""
    out = np.empty(values.shape[0], dtype=np.int64)
    state = bank.state
    for r, (row, agent) in enumerate(zip(values.tolist(), rows.tolist())):
        best, pick, n_opt, s = float("inf"), -1, 0, None
        for i, c in enumerate(row):
            if c < best:
                best, pick, n_opt = c, i, 1
            elif c == best and c != float("inf"):
                n_opt += 1
                if s is None:
                    s = int(state[agent])
                s, u = next_double_from(s)
                if u <= 1.0 / n_opt:
                    pick = i
        if s is not None:
            state[agent] = s
        out[r] = pick
    return out


def _rows_slow(values, events, at_min, u, out, tied) -> np.ndarray:
    for r, b in enumerate(tied):
        ties = np.flatnonzero(at_min[r]) + 1
        draw_of = np.cumsum(events[r])[ties - 1] - 1
        ok = np.flatnonzero(u[r, draw_of] <= 1.0 / np.arange(2, ties.size + 2))
        if ok.size:
            out[b] = ties[ok[-1]]
    return out


def combination_bits(k: int) -> np.ndarray:
    """(2^k, k) bools: combination i takes child j's new response when bit j of i is set."""
    i = np.arange(1 << k)
    return ((i[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)


def score_combinations(
    model: GlobalCost,
    others: np.ndarray,  # (B, D): G_prev minus the children's previous responses
    prev: np.ndarray,  # (B, k, D)
    new: np.ndarray,  # (B, k, D)
    others_d: np.ndarray,  # (B,) the same for the local-cost sum ...
    others_q: np.ndarray,  # (B,) ... and the sum of squares
    prev_d: np.ndarray, new_d: np.ndarray, prev_q: np.ndarray, new_q: np.ndarray,  # (B, k)
    n: np.ndarray, alpha: np.ndarray, beta: np.ndarray,  # (B,)
) -> np.ndarray:
    """Objective of each of the 2^k accept/keep combinations of the children: (B, 2^k)."""
    k = prev.shape[1]
    bits = combination_bits(k)  # (C, k)
    combo = np.zeros((others.shape[0], bits.shape[0], others.shape[1]))
    combo_d = np.zeros((others.shape[0], bits.shape[0]))
    combo_q = np.zeros_like(combo_d)
    for j in range(k):  # children in order, as the reference adds them
        take = bits[None, :, j]
        combo += np.where(take[..., None], new[:, None, j, :], prev[:, None, j, :])
        combo_d += np.where(take, new_d[:, None, j], prev_d[:, None, j])
        combo_q += np.where(take, new_q[:, None, j], prev_q[:, None, j])
    g = model(others[:, None, :] + combo)
    return objective(g, others_d[:, None] + combo_d, others_q[:, None] + combo_q,
                     n[:, None], alpha[:, None], beta[:, None])


@dataclass(frozen=True, slots=True)
class PlanBatch:
    """Plans of B agents laid out for one batched scoring; padding slots score +inf."""

    dim: int
    local: np.ndarray  # (B, L) local cost of each plan
    s1: np.ndarray  # (B, L) Σp
    s2: np.ndarray  # (B, L) Σp²
    sw: np.ndarray  # (B, L) Σw·p
    valid: np.ndarray | None  # (B, L) False on padding; None when nothing is padded
    flat_idx: np.ndarray | None = None  # (B, L, K) indices into base_ext.ravel(), sparse only
    val: np.ndarray | None = None  # (B, L, K), None when every value is 1
    dense: np.ndarray | None = None  # (B, L, D), dense only
    dense_t: np.ndarray | None = None  # the same as (D, B, L), for scoring dims-first

    @classmethod
    def build(cls, plan_sets: Sequence[PlanSet], locals_: Sequence[np.ndarray], model: GlobalCost) -> PlanBatch:
        b = len(plan_sets)
        dim = plan_sets[0].dim
        lmax = max(len(p) for p in plan_sets)
        padded = any(len(p) != lmax for p in plan_sets)
        local = np.zeros((b, lmax))
        s1, s2, sw = np.zeros((b, lmax)), np.zeros((b, lmax)), np.zeros((b, lmax))
        valid = np.zeros((b, lmax), dtype=bool)
        for r, (ps, lc) in enumerate(zip(plan_sets, locals_)):
            c1, c2, cw = ps.constants(model)
            size = len(ps)
            local[r, :size], s1[r, :size], s2[r, :size], sw[r, :size] = lc, c1, c2, cw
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
            return cls(ps.dim, local[None], c1[None], c2[None], cw[None], None,
                       ps.idx[None], None if ps.unit else ps.val[None])
        return cls(ps.dim, local[None], c1[None], c2[None], cw[None], None, dense=ps.as_dense()[None],
                   dense_t=ps.as_dense_t())

    def add_selected(self, target: np.ndarray, sel: np.ndarray, sign: float = 1.0) -> None:
        """target[b] += sign·(plan sel[b] of agent b), in place; rows with sel < 0 are left alone."""
        rows = np.flatnonzero(sel >= 0)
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

    def dots(self, base: np.ndarray) -> np.ndarray:
        """Σ base·p for every sparse plan: (B, L)."""
        ext = np.zeros((base.shape[0], self.dim + 1))
        ext[:, : self.dim] = base
        gathered = ext.ravel()[self.flat_idx]
        return gathered.sum(axis=-1) if self.val is None else (gathered * self.val).sum(axis=-1)


def score_plans(
    model: GlobalCost,
    base: np.ndarray,  # (B, D): G_prev − own_prev − A_prev + A
    plans: PlanBatch,
    cur_d: np.ndarray, cur_q: np.ndarray,  # (B,) predicted local-cost sums without the own plan
    n: np.ndarray, alpha: np.ndarray, beta: np.ndarray,  # (B,)
) -> np.ndarray:
    """Objective of each own plan p on x = base + p: (B, L), +inf on padding.

    Dense plans are scored on the full responses in the reference's arithmetic; sparse ones from
    moments (exact for their integer values), touching only each plan's non-zeros.
    """
    if plans.dense_t is not None and not model.integral:
        # x laid out dims-first, (D, B, L): the reference's left-to-right sums become plain
        # row-after-row reductions, with no prefix-sum array
        g = model.direct(base.T[:, :, None] + plans.dense_t, axis=0)
    elif plans.dense is not None:
        g = model(base[:, None, :] + plans.dense)
    else:
        b1, b2, bw = model.moments(base)
        dots = plans.dots(base)
        g = model.from_moments(b1[:, None] + plans.s1, b2[:, None] + 2.0 * dots + plans.s2, bw[:, None] + plans.sw)
    loc = plans.local
    out = objective(g, cur_d[:, None] + loc, cur_q[:, None] + loc * loc, n[:, None], alpha[:, None], beta[:, None])
    if plans.valid is not None:
        out = np.where(plans.valid, out, np.inf)
    return out
