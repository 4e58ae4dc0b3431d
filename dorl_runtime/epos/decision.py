"""One agent core's decision under integer arithmetic, incremental over each plan's non-zeros.

Under integer arithmetic (sparse integer plans and an integer goal: the drones) an agent decides
from the moments Σx, Σx², Σg·x of its candidate responses, and every moment is an exact integer,
so any way of adding them up gives the same bits (`GlobalCost.from_moments`). The shared kernels
(`kernels.children_objective`, `kernels.plan_objective`) build every candidate's full response to
get there: for one agent with 64 plans of 1 920 values and about ten ones each, dozens of array
passes and their numpy call overhead. This module computes the same numbers from a few products:

- the rows m = [G − g, d_1 … d_k] (G itself for costs other than rmse and sqr), d_j = new_j −
  prev_j the change of child j's response, and their dot products, a (k+1)² table;
- a child combination S responds x = G + Σ_{j∈S} d_j, so ‖x − g‖² = t₀₀ + 2Σ_{j∈S} t₀ⱼ +
  Σ_{i,j∈S} tᵢⱼ (and likewise Σx, Σx², Σg·x);
- the own plans then score x = base + p with base = G − own_prev − A_prev + A = G − own_prev +
  Σ_{j∈S} d_j: with R = base − g, ‖x − g‖² = ‖R‖² + 2·(R·p + Σp²/2), where R·p comes from one
  gather of the rows at each plan's non-zeros, less the overlap of the previous plan with p
  (cached per previous plan); for 0/1 plans this is Σ_nz(2(base − g) + 1) over p's ones;
- rmse and sqr without α and β rank candidates by that bracket alone: squared errors are exact
  integers below 2^40, which stay distinct through /D and √ (as in `fast_sparse.py`), so the
  bracket has the objective's order and its exact ties, and `reservoir_argmin` draws and picks
  the same; otherwise the objective is formed from the exact moments as the kernels form it.

Selections are the kernels' to the bit while every sum is an exact integer. `load` establishes
that for the vectors a decision reads from its peers (the global response and the children's new
responses must be integers, of squared norm below 2^36 together; plans and goal are checked
once); the core goes back to the shared kernels for good when one fails (only a faulty peer sends
such a vector). Within these bounds every sum either path forms stays below 2^48.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from dorl_runtime.epos.costs import GlobalCost, objective
from dorl_runtime.epos.kernels import PlanBatch, Responses, Weights, combination_bits
from dorl_runtime.epos.plans import PlanSet

_INPUT_LIMIT = 2.0**36  # ‖v‖² of the vectors a decision reads (plans, goal, G, responses)
_SHORTCUT_LIMIT = 2.0**40  # squared errors below this stay distinct through /D and sqrt
_PY_CHILDREN = 3  # up to this many children (8 combinations) the table is handled in plain floats


@functools.cache
def _subsets(k: int) -> tuple[tuple[int, ...], ...]:
    """Per combination (`combination_bits` order), the rows 1 … k of the children it takes."""
    return tuple(tuple(j + 1 for j in range(k) if c >> j & 1) for c in range(1 << k))


@functools.cache
def _quad_terms(k: int) -> tuple[tuple[int, ...], ...]:
    """Per combination S: the entries of the flat (k+1)² table whose sum is ‖m₀ + Σ_{j∈S} m_j‖²
    (each cross term appears twice, as (i, j) and (j, i))."""
    n = k + 1
    return tuple(tuple(i * n + j for i in (0, *s) for j in (0, *s)) for s in _subsets(k))


@functools.cache
def _takes(k: int) -> tuple[tuple[bool, ...], ...]:
    """`combination_bits(k)` as tuples of Python bools."""
    return tuple(tuple(bool(b) for b in row) for row in combination_bits(k))


def _taken(k: int, choice: int) -> tuple[int, ...]:
    """The rows 1 … k of the children combination `choice` takes (a table for the few children
    of the usual trees, computed for more: 2^16 combinations would make a large table)."""
    return _subsets(k)[choice] if k <= _PY_CHILDREN else tuple(j + 1 for j in range(k) if choice >> j & 1)


@functools.cache
def _bits(k: int) -> np.ndarray:
    """`combination_bits(k)` as 0/1 floats, for exact integer products with the table."""
    bits = combination_bits(k).astype(np.float64)
    bits.setflags(write=False)
    return bits


class SparseDecider:
    """One agent's plans laid out for the incremental decision (see the module docstring).

    Built once per core. One iteration's decision is `load` (the peers' vectors), then
    `children` and `accept` at an inner node, then `plan`, then `respond`; each step gives
    exactly what its kernel counterpart gives (`plan` and `children` may give an order-equivalent
    key instead of the objective).
    """

    def __init__(self, plans: PlanSet, batch: PlanBatch, model: GlobalCost) -> None:
        d = plans.dim
        self.dim, self.model, self.batch = d, model, batch
        self.name = model.name
        self.sq_form = model.name in ("rmse", "sqr")
        self.goal = model.goal if model.goal is not None else np.zeros(d)
        self.gg = float(model.gg)
        self.idx, self.val = plans.idx, plans.val  # (L, K), padded with index d and value 0
        self.idx_t = np.ascontiguousarray(plans.idx.T)  # (K, L): gathers reduce row after row
        self.val_t = None if plans.unit else np.ascontiguousarray(plans.val.T)
        keep = plans.idx < d
        self.plan_idx = [plans.idx[l][keep[l]] for l in range(len(plans))]  # each plan's non-zeros
        self.plan_val = [plans.val[l][keep[l]] for l in range(len(plans))]
        self.c1, self.c2, self.cw = batch.s1[0], batch.s2[0], batch.sw[0]  # Σp, Σp², Σg·p
        self.c1_list, self.c2_list, self.cw_list = self.c1.tolist(), self.c2.tolist(), self.cw.tolist()
        self.half_c2 = 0.5 * self.c2  # exact: a half-integer at worst
        self.norm_p = math.sqrt(float(self.c2.max(initial=0.0)))
        self.local = batch.local[0].tolist()  # (c, c²) per plan
        self.lc, self.lc2 = batch.local[0, :, 0].copy(), batch.local[0, :, 1].copy()
        self.lin = np.empty((d, 2))  # columns 1 and g: Σv and Σg·v of every row in one product
        self.lin[:, 0] = 1.0
        self.lin[:, 1] = self.goal
        # per child count: the rows m, and flags for the integer test
        self._rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._offsets: dict[int, np.ndarray] = {}  # per previous plan: see `_offset`
        # this decision's: the rows, their table and sums, the children taken
        self.ext = np.zeros(d + 1)  # the gather buffer: a base, then a 0 for the plans' padding
        self._m = self._t = self._lin = None
        self._k = self._choice = 0  # this decision's child count, and the combination taken

    @classmethod
    def build(cls, plans: PlanSet, batch: PlanBatch, model: GlobalCost) -> SparseDecider | None:
        """The decider of a core whose batch is scored sparsely (integer arithmetic), or None."""
        if not (model.integral and plans.sparse and batch.source is plans):
            return None
        if not (float(batch.s2.max(initial=0.0)) < _INPUT_LIMIT and model.gg < _INPUT_LIMIT):
            return None
        return cls(plans, batch, model)

    # --- the peers' vectors ------------------------------------------------------------------

    def load(self, rows: np.ndarray, prev: Responses) -> bool:
        """Take this decision's vectors: `rows` (k+1, D) is G, then each child's new response,
        `prev` the children's responses as held ((1, k, D)). False if they do not fit the
        exact-integer arithmetic: a non-integer (NaN included) or ‖rows‖² ≥ 2^36 (±inf included);
        nothing is kept then."""
        if not np.vdot(rows, rows) < _INPUT_LIMIT:
            return False
        k = rows.shape[0] - 1
        bufs = self._rows.get(k)
        if bufs is None:  # a leaf's one row is the gather buffer itself
            m = self.ext[None, :-1] if k == 0 else np.empty((k + 1, self.dim))
            bufs = self._rows[k] = (m, np.empty((k + 1, self.dim), dtype=bool))
        m, flags = bufs
        np.floor(rows, out=m)
        np.not_equal(m, rows, out=flags)
        if np.count_nonzero(flags):
            return False
        if self.sq_form:
            np.subtract(rows[0], self.goal, out=m[0])
        else:
            m[0] = rows[0]
        if k:
            np.subtract(rows[1:], prev.vec[0], out=m[1:])
        self._m, self._k, self._choice = m, k, 0
        # the table m·mᵀ, flat: row 0 by itself, the rest in one product (m @ m.T itself takes
        # BLAS's symmetric kernel, several times slower on so few rows)
        t00 = float(np.dot(m[0], m[0]))
        if k:
            part = (m @ m[1:].T).tolist()  # (k+1, k): rows 0 … k against rows 1 … k
            top = part[0]
            t = [t00, *top]
            for i in range(k):
                t.append(top[i])
                t += part[i + 1]
        else:
            t = [t00]
        self._t = t
        self._lin = None if self.sq_form else (m @ self.lin).tolist()  # per row: Σv, Σg·v
        return True

    # --- the children's combinations ---------------------------------------------------------

    def children(self, prev_local: np.ndarray, new_local: np.ndarray, G_local: np.ndarray, n: float,
                 weights: Weights) -> np.ndarray | list[float]:
        """`kernels.children_objective` of a batch of one, (2^k,), or an order-equivalent key.

        `prev_local` (1, k, 2) and `new_local` (k, 2) the children's local-cost sums as held and
        as sent; `G_local` G's."""
        k, t = self._k, self._t
        if k <= _PY_CHILDREN:  # exact integers: each sum is the same whatever its order
            sq = [sum(map(t.__getitem__, terms)) for terms in _quad_terms(k)]
        else:
            ext = np.ones((1 << k, k + 1))  # row 0 of m is in every combination
            ext[:, 1:] = _bits(k)
            sq = np.einsum("ci,ij,cj->c", ext, np.array(t).reshape(k + 1, k + 1), ext).tolist()
        # sq: ‖x − g‖² of each combination, ‖x‖² unless sq_form
        if self.sq_form:
            if not weights.any_weight and max(sq) < _SHORTCUT_LIMIT:
                return sq  # the squared errors themselves
            g = self._from_sq(np.array(sq))
        else:
            lin = self._lin  # per row: Σv, Σg·v (exact integers)
            if k <= _PY_CHILDREN:
                s1 = np.array([lin[0][0] + sum(lin[j][0] for j in s) for s in _subsets(k)])
                sg = np.array([lin[0][1] + sum(lin[j][1] for j in s) for s in _subsets(k)])
            else:
                s1, sg = (lin[0] + _bits(k) @ np.array(lin[1:])).T
            g = self.model.from_moments(s1, np.array(sq), sg)
        if not weights.any_weight:
            return g
        # `kernels.combination_local_sums`, in its order: G's sums less every previous child's,
        # plus each child's new or previous sums as the combination takes them
        (t1, t2), prev_l, new_l = G_local.tolist(), prev_local[0].tolist(), new_local.tolist()
        for p1, p2 in prev_l:
            t1 -= p1
            t2 -= p2
        dsum, dsq = [], []
        for take in combination_bits(k).tolist():
            c1 = c2 = 0.0
            for j, on in enumerate(take):
                c1 += new_l[j][0] if on else prev_l[j][0]
                c2 += new_l[j][1] if on else prev_l[j][1]
            dsum.append(t1 + c1)
            dsq.append(t2 + c2)
        return self._weigh(g, np.array(dsum), np.array(dsq), n, weights)

    def accept(self, choice: int, prev: Responses, rows: np.ndarray, new_local: np.ndarray
               ) -> tuple[Responses, Responses, list[bool]]:
        """`kernels.accept_children` of a batch of one: the children's responses as now held, their
        sum A and the approvals; `choice` is a combination index (2^k − 1: every child), `rows`
        as for `load`."""
        k = rows.shape[0] - 1
        take = _takes(k)[choice] if k <= _PY_CHILDREN else tuple(bool(choice >> j & 1) for j in range(k))
        self._choice = choice
        if all(take):
            vec, local = rows[1:], new_local
        elif not any(take):
            vec, local = prev.vec[0], prev.local[0]
        else:
            pv = prev.vec[0]
            vec = np.array([rows[1 + j] if t else pv[j] for j, t in enumerate(take)])
            nl, pl = new_local.tolist(), prev.local[0].tolist()
            local = np.array([nl[j] if t else pl[j] for j, t in enumerate(take)])
        # exact integers: any order gives the kernel's sum (no response holds a −0.0 to lose)
        total = vec[0] + vec[1] if k == 2 else np.add.reduce(vec, axis=0)
        s, sq = 0.0, 0.0
        for a, b in local.tolist():  # the local sums are real numbers: the kernel's order, in floats
            s += a
            sq += b
        return Responses(vec[None], local[None]), Responses(total[None], np.array([[s, sq]])), list(take)

    # --- the own plans -----------------------------------------------------------------------

    def plan(self, prev_sel: int, G_local: np.ndarray, prev_agg: Responses, agg: Responses, n: float,
             weights: Weights) -> np.ndarray:
        """`kernels.plan_objective` of a batch of one, (L,), or an order-equivalent key."""
        m, t, ext = self._m, self._t, self.ext
        k = self._k
        taken = _taken(k, self._choice)
        # a = m₀ + Σ_{j∈S} d_j: the base (less g, under sq_form) but for the previous plan, in
        # the gather buffer (whose slot d, 0, is what the plans' padding reads)
        if taken:
            np.add(m[0], m[taken[0]], out=ext[:-1])
            for j in taken[1:]:
                ext[:-1] += m[j]
        elif m.base is not ext:
            ext[:-1] = m[0]
        gathered = ext[self.idx_t]  # (K, L)
        if self.val_t is not None:
            gathered *= self.val_t
        key = np.add.reduce(gathered, axis=0)  # Σ_nz a·p
        if not taken:
            a2 = t[0]  # ‖a‖²
        elif k <= _PY_CHILDREN:
            a2 = sum(map(t.__getitem__, _quad_terms(k)[self._choice]))
        else:
            rows_a = (0, *taken)
            a2 = sum(t[i * (k + 1) + j] for i in rows_a for j in rows_a)
        if prev_sel >= 0:
            a_prev = float(key[prev_sel])
            key += self._offset(prev_sel)  # − Σ p_prev·p (+ Σp²/2 under sq_form)
            a2 += self.c2_list[prev_sel] - 2.0 * a_prev  # ‖a − p_prev‖²
        elif self.sq_form:
            key += self.half_c2
        # key: base·p, or under sq_form R·p + Σp²/2 = (‖x − g‖² − ‖R‖²)/2 with R = base − g;
        # a2: ‖base‖² (‖R‖²)
        if self.sq_form:
            reach = math.sqrt(a2) + self.norm_p
            if not weights.any_weight and reach * reach < _SHORTCUT_LIMIT:
                return key
            key *= 2.0
            key += a2
            g = self._from_sq(key)
        else:
            lin = self._lin
            b1 = lin[0][0] + sum(lin[j][0] for j in taken)
            bg = lin[0][1] + sum(lin[j][1] for j in taken)
            if prev_sel >= 0:
                b1 -= self.c1_list[prev_sel]
                bg -= self.cw_list[prev_sel]
            key *= 2.0
            key += a2
            key += self.c2
            g = self.model.from_moments(b1 + self.c1, key, bg + self.cw)
        if not weights.any_weight:
            return g
        # `kernels.plan_local_sums`, in its order: G's sums less the previous subtree's, plus the
        # children's now held, less the previous plan's, plus each plan's
        (t1, t2), (p1, p2), (a1, a2_) = G_local.tolist(), prev_agg.local[0].tolist(), agg.local[0].tolist()
        t1, t2 = t1 - p1 + a1, t2 - p2 + a2_
        if prev_sel >= 0:
            t1, t2 = t1 - self.local[prev_sel][0], t2 - self.local[prev_sel][1]
        else:
            t1, t2 = t1 - 0.0, t2 - 0.0
        return self._weigh(g, t1 + self.lc, t2 + self.lc2, n, weights)

    def respond(self, agg: Responses, sel: int) -> tuple[np.ndarray, float, float]:
        """`kernels.subtree_response` of a batch of one: A + plan sel, Σ local cost, Σ local cost²."""
        vec = agg.vec[0].copy()
        vec[self.plan_idx[sel]] += self.plan_val[sel]
        s, sq = agg.local[0].tolist()
        c, c2 = self.local[sel]
        return vec, s + c, sq + c2

    # --- helpers -----------------------------------------------------------------------------

    def _offset(self, q: int) -> np.ndarray:
        """What the previous plan q changes in every own plan p's key, (L,): −Σ p_q·p, plus Σp²/2
        under sq_form (exact integers and halves); kept per q (an agent returns to few plans)."""
        hit = self._offsets.get(q)
        if hit is None:
            row = np.zeros(self.dim + 1)
            row[self.plan_idx[q]] = self.plan_val[q]
            gathered = row[self.idx_t]
            if self.val_t is not None:
                gathered *= self.val_t
            hit = -np.add.reduce(gathered, axis=0)
            if self.sq_form:
                hit += self.half_c2
            self._offsets[q] = hit
        return hit

    @staticmethod
    def _weigh(g: np.ndarray, dsum: np.ndarray, dsq: np.ndarray, n: float, weights: Weights) -> np.ndarray:
        """`kernels.weigh` of a batch of one: `costs.objective` itself, on this agent's α and β."""
        return objective(g, dsum, dsq, n, float(weights.alpha[0, 0]), float(weights.beta[0, 0]),
                         any_alpha=weights.any_alpha)

    def _from_sq(self, sq: np.ndarray) -> np.ndarray:
        """rmse or sqr of exact squared errors, as `GlobalCost.from_moments` finishes them."""
        if self.name == "sqr":
            return sq
        return np.sqrt(sq / float(self.dim))
