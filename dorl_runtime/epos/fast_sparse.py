"""The fast path for integer problems (sparse integer plans, integer goal: the drones' case).

Agents decide from moments of the candidate responses (`GlobalCost.from_moments`), and with
integer responses every moment is an exact integer: summing them in another order, or through a
matrix product, gives the same bits. That freedom is what this path uses:

- a node's 2^k child combinations are G + Σ_{j∈S} d_j with d_j = new_j − prev_j, so their moments
  come from a small Gram matrix of the d_j and their products with G, g and 1, and the chosen
  aggregate is A = A_prev + Σ_{j∈S} d_j;
- the own plans on x = base + p need Σbase·p: one gather over each plan's few ones;
- base = G − (own previous subtree response) + A, since own_prev + A_prev is exactly the
  subtree response the agent had;
- leaves need nothing from this iteration, so all of them decide in one batch up front, and
  the tree's positions are laid out so that every decision group is a contiguous block of rows.

The local-cost sums are real numbers, so they are added in the cores' order, by the shared
kernels themselves (`combination_local_sums`, `plan_local_sums`, `PlanBatch.local`). The result is
the cores' result to the bit (tests compare them).

Why a second kernel for the response arithmetic: `kernels.children_objective` and
`kernels.plan_objective` are the definition, and the generic path runs them as written; they
build every combination's and every plan's full D-vector, which for drone plans (D = 1 920, a few
dozen ones each) costs tens of times more than the moments. Each step below says which term of
the definition it computes.
"""

from __future__ import annotations

import time

import numpy as np

from dorl_runtime.epos.costs import _EPS, GlobalCost, local_costs
from dorl_runtime.epos.kernels import (
    PlanBatch, StopRule, Weights, accepted_children, combination_bits, combination_local_sums, plan_local_sums,
    reservoir_argmin_rows, valid_combinations, weigh,
)
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult
from dorl_runtime.epos.rng import JavaRandomBank, agent_seed
from dorl_runtime.epos.tree import Tree, order_members

_any = np.logical_or.reduce  # the ufunc itself: ndarray.any goes through a Python-level wrapper first

_SHORTCUT_LIMIT = float(2**40)  # squared errors below this stay distinct through /D and sqrt
_EXACT_LIMIT = float(2**52)  # every moment and response value below this is an exact integer
# near-tie band of the reference-arithmetic mode: candidates whose moment-form objective lies within
# this (relative, plus as much absolute) of the running minimum are recomputed in the reference's
# order; both forms' rounding errors are ~1e-13 relative, so anything outside the band compares
# the same way in either (see `SparseRun` and docs/epos.md)
_NEAR_TIE = 1e-6


def reference_mode_fits(problem: EposProblem, config: EposConfig) -> bool:
    """Whether `SparseRun` can give the reference arithmetic's selections for this problem: sparse
    integer plans, an integer goal and every moment an exact integer (well below 2^53)."""
    if not problem.integral:
        return False
    peak = max(float(np.abs(p.val).max()) for p in problem.plans)
    goal = 0.0 if problem.goal is None else float(np.abs(problem.goal).max(initial=0.0))
    return problem.dim * (2.0 * problem.agents * peak + goal) ** 2 < _EXACT_LIMIT


def _left_to_right(rows: np.ndarray) -> np.ndarray:
    """Each row's sum, added left to right as the reference's loop adds (`np.sum` is pairwise).

    A few rows are scanned as they lie; more are laid out dims-first (`_top_to_bottom`).
    """
    if rows.shape[0] <= max(_SCAN_ROWS, 1):
        return np.add.accumulate(rows, axis=1)[:, -1]
    return _top_to_bottom(np.ascontiguousarray(rows.T))


def _top_to_bottom(cols: np.ndarray) -> np.ndarray:
    """Each column's sum of a C-contiguous (D, M) array, M ≥ 2, added top to bottom: numpy's
    reduction over axis 0 adds row after row, vectorised across the columns (a single column,
    one contiguous run, it would sum pairwise)."""
    return np.add.reduce(cols, axis=0)


_SCAN_ROWS = 10  # up to this many candidates a row scan beats the dims-first reduction (measured: ~12)


def _unique(keys: np.ndarray, bound: int) -> tuple[np.ndarray, np.ndarray]:
    """`np.unique(keys, return_inverse=True)` for keys in [0, bound), by a table (a tenth of
    `np.unique`'s cost on the few keys of a decision)."""
    present = np.zeros(bound, dtype=bool)
    present[keys] = True
    rank = np.cumsum(present) - 1
    return present.nonzero()[0], rank[keys]


class _GroupShape:
    """The tables of one decision group (positions a..b−1, which decide together) that depend on
    the tree alone: shared, read-only, by every run of the same shape (see `_Shape`)."""

    def __init__(self, a: int, b: int, tree: Tree, k: int, dim: int, width: int) -> None:
        u = tree.size
        self.a, self.b = a, b
        self.pos = np.arange(a, b)
        self.rows = np.arange(b - a)
        self.ch = tree.children[a:b]  # (B, k), u where a child is missing
        self.has = tree.has_child[a:b]
        self.inner = bool(self.has.any())
        self.c0, self.c1 = min(k * a + 1, u), min(k * b + 1, u)  # the children, contiguous
        self.full = bool(self.has.all())
        self.combo_pad = np.where(valid_combinations(tree.n_children[a:b], k), 0.0, np.inf)
        self.batch_off = (np.arange(b - a) * (dim + 1))[:, None, None]  # PlanBatch.flat_idx's row offsets
        self.wide_off = (np.arange(b - a) * width)[:, None, None]  # offsets of rows `width` wide
        self.zero_weights = Weights.of(np.zeros(b - a), np.zeros(b - a))  # the weights of an unweighted run
        for arr in (self.pos, self.rows, self.combo_pad, self.batch_off, self.wide_off):
            arr.setflags(write=False)


class _Shape:
    """What a run's set-up derives from the membership, k and D alone — the heap order, the tree,
    its decision groups, the approval paths. A world's every period has the same drones, so this
    is built once and shared, read-only (every array is write-protected), by all runs of that
    shape (`_shape`) instead of once a period."""

    def __init__(self, ids: tuple[int, ...], k: int, dim: int) -> None:
        self.order = order_members(ids)
        index_of = {aid: i for i, aid in enumerate(ids)}
        self.pidx = np.array([index_of[a] for a in self.order])  # position -> problem index
        self.problem_order = np.argsort(self.pidx)
        self.u = u = len(ids)
        self.tree = tree = Tree(u, k)
        self.bits = combination_bits(k).astype(np.float64)  # (C, k)
        # decision groups: all leaves first (they need nothing from this iteration), then the
        # inner nodes depth by depth, deepest first; heap order makes each a block of positions
        self.n_inner = n_inner = int((tree.n_children > 0).sum())
        spans = [(n_inner, u)] if n_inner < u else []
        for lvl in reversed(tree.levels):
            a, b = int(lvl[0]), min(int(lvl[-1]) + 1, n_inner)
            if a < b:
                spans.append((a, b))
        self.groups = [_GroupShape(a, b, tree, k, dim, dim + 3) for a, b in spans]
        self.n_fresh = tree.subtree.astype(np.float64)
        self.n_full = np.full(u, float(u))
        self.all_kept = np.ones(u, dtype=bool)
        # path[p]: flat indices of the approvals on the way from the root down to p (a subtree is
        # kept only if every one of them approved), padded with an always-True entry
        self.path = np.full((u, max(len(tree.levels) - 1, 1)), u * k, dtype=np.int64)
        for p in range(1, u):
            q, j = p, 0
            while q > 0:
                self.path[p, j] = tree.parent[q] * k + tree.slot[q]
                q, j = int(tree.parent[q]), j + 1
        for arr in (self.pidx, self.problem_order, self.n_fresh, self.n_full, self.all_kept, self.path, self.bits,
                    tree.children, tree.n_children, tree.has_child, tree.parent, tree.slot, tree.subtree,
                    *tree.levels, *(a for gs in self.groups for a in (gs.ch, gs.has))):
            arr.setflags(write=False)


_SHAPES: dict[tuple, _Shape] = {}
_SHAPES_MAX = 64  # distinct (membership, k, D) kept; a world uses one


def _shape(ids: tuple[int, ...], k: int, dim: int) -> _Shape:
    key = (ids, k, dim)
    hit = _SHAPES.get(key)
    if hit is None:
        if len(_SHAPES) >= _SHAPES_MAX:
            _SHAPES.clear()
        hit = _SHAPES[key] = _Shape(ids, k, dim)
    return hit


_ELEMENTWISE_LOCAL = ("disc", "pref")  # local costs computed value by value (`costs.local_costs`)


def _stacked_batches(plans, local_name: str, layout: GlobalCost, shape: _Shape, dim: int):
    """Every group's `PlanBatch` and plan columns (B, L, K) from one stacked layout of all the
    agents' plans, or None where that layout does not apply.

    `PlanBatch.build` asks each plan set for its Σp, Σp², Σg·p and lays them out group by group;
    for unit plans (0/1, the drones') of one count L per agent, one (U, L, K) index array gives
    them all at once: Σp = Σp² = the count of real entries and Σg·p = Σ of g at them, exact
    integers, so the same bits whatever the order or the padding (zeros added). A goal with a
    −0.0 could change a sum's sign of zero with the padding, and one so large that the sums
    stop being exact could change their rounding: both take `PlanBatch.build`.
    """
    L = len(plans[0])
    if not all(p.unit and len(p) == L for p in plans):
        return None
    goal = layout.goal
    kmax = max(p.idx.shape[1] for p in plans)
    if goal is not None and (bool(np.any(np.signbit(goal) & (goal == 0.0)))
                             or float(np.abs(goal).max(initial=0.0)) * kmax >= _EXACT_LIMIT):
        return None
    u = len(plans)
    idx = np.full((u, L, kmax), dim, dtype=np.int64)
    costs = np.empty((u, L))
    for r, p in enumerate(plans):
        idx[r, :, : p.idx.shape[1]] = p.idx
        costs[r] = p.costs
    if local_name in _ELEMENTWISE_LOCAL:
        lc = local_costs(local_name, costs)
    else:
        lc = np.stack([local_costs(local_name, c) for c in costs])
    local = np.empty((u, L, 2))  # `_with_squares`: c beside c²
    local[:, :, 0] = lc
    np.multiply(lc, lc, out=local[:, :, 1])
    # sums of K exact integers as matrix products (any order, the same integer): a third of the
    # time of reductions over a short last axis
    ones = np.ones(kmax)
    s1 = (idx < dim).astype(np.float64) @ ones
    g_ext = np.zeros(dim + 1)
    if goal is not None:
        g_ext[:dim] = goal
    sw = np.take(g_ext, idx) @ ones
    out = []
    for gs in shape.groups:
        a, b = gs.a, gs.b
        cols = idx[a:b]
        out.append((PlanBatch(dim, local[a:b], s1[a:b], s1[a:b].copy(), sw[a:b], None, cols + gs.batch_off, None),
                    cols))
    return out, 1.0 if s1.any() else 0.0


class _Group:
    """One decision group of a run: its shape's static tables, its plans, and its buffers."""

    def __init__(self, gs: _GroupShape, batch: PlanBatch, local_idx: np.ndarray, dim: int, width: int,
                 ext: np.ndarray, ext_prev: np.ndarray) -> None:
        self.a, self.b, self.pos, self.rows = gs.a, gs.b, gs.pos, gs.rows
        self.ch, self.has, self.inner, self.c0, self.c1, self.full = gs.ch, gs.has, gs.inner, gs.c0, gs.c1, gs.full
        self.combo_pad = gs.combo_pad
        self.batch = batch
        a, b = gs.a, gs.b
        # plan indices re-based onto rows of `width` columns; padding points at column `dim`, a
        # scratch column that gathers read as 0 and scatters may dirty
        self.local_idx = local_idx  # (B, L, K) columns of each plan's values in its row
        self.gather_idx = local_idx + gs.wide_off
        self.scatter_idx = self.gather_idx + a * width
        self.ext = ext  # (B, width) the base, with a scratch column that stays 0
        # last iteration's bases: the two buffers swap every iteration, so that finding the agents
        # whose base changed copies nothing; NaN never equals a base: at first every one changed
        # (both are the group's rows of two blocks the run allocates once for all groups)
        self.ext_prev = ext_prev
        # reference-arithmetic costs of plans already recomputed, valid while the agent's base is
        # the one they were computed on (a converged tree repeats its bases iteration after
        # iteration): `_plans` clears a row whenever its base differs from the last iteration's
        self.cache_vals = np.full(batch.s1.shape, np.nan)
        self.obj = None  # the last iteration's objective (unweighted runs)
        # leaves after the first iteration: base = G − the held plan's vector, never materialised
        # (see `SparseRun._plans`); hsel: the held plans the last objective was computed on
        self.lazy = False
        self.hsel: np.ndarray | None = None


class SparseRun:
    """The fast path's run for an integer problem; `run()` gives the cores' result.

    Under integer arithmetic (the drones') agents decide from the moments. Under the reference's
    arithmetic (I-EPOS datasets of 0/1 or integer plans, `dorl epos run`) every candidate
    response is still an exact integer vector — the same bits in either path — but the reference
    rounds inside var, epos-rmse, xcorr and rss (rmse and sqr of integers are exact in both), and
    candidates that tie exactly in the moments can differ by an ulp there, which decides I-EPOS's
    argmin and tie draws. So the moments only sort the candidates out: those within `_NEAR_TIE`
    of a running minimum of the argmin's scan are recomputed exactly as the reference computes
    them (`GlobalCost.direct` on the dense response), and the scan runs on these values. A
    candidate outside the band is above or below the running minimum in both arithmetics, so it
    draws nothing and switches the same way: the selections are the reference's, to the bit.

    What a settled tree repeats is not recomputed, and nothing reused is approximate: without α
    and β an agent's plan objectives are a function of its base alone, so a group whose bases
    are all as last time reuses last time's objectives; a recomputed cost is kept per agent and
    plan while the agent's base stays the same; a node none of whose children changed has one
    response under every combination, so its combinations tie exactly in either arithmetic.
    """

    def __init__(self, problem: EposProblem, config: EposConfig, *, model: GlobalCost | None = None) -> None:
        """`model`: `problem.model(config)` from a caller that has already checked that this path
        fits the problem (`run_fast`); without it both are done here."""
        self.cfg = config
        if model is None:
            model = problem.model(config)
            if not problem.integral or not (model.integral or reference_mode_fits(problem, config)):
                raise ValueError("the sparse fast path needs an integer problem")
        self.model: GlobalCost = model
        self.u, self.dim, self.k = problem.agents, problem.dim, config.children
        shape = _shape(tuple(problem.ids), self.k, self.dim)
        self.order, self.pidx, self.problem_order = shape.order, shape.pidx, shape.problem_order
        self.width = self.dim + 3  # response | scratch | Σ local | Σ local²
        self.tree = tree = shape.tree
        plans = [problem.plans[i] for i in self.pidx]
        alpha, beta = config.weights(self.u)
        self.alpha, self.beta = alpha[self.pidx], beta[self.pidx]
        self.weighted = bool(np.any(self.alpha > 0) or np.any(self.beta > 0))
        self.bank = JavaRandomBank([agent_seed(config.seed, a) for a in self.order])
        self.goal = self.model.goal if self.model.goal is not None else np.zeros(self.dim)
        self.bits = shape.bits
        # plans laid out sparsely, with their moments, whichever arithmetic decides
        layout = self.model if self.model.integral else GlobalCost.build(
            self.model.name, self.model.goal, self.dim, integral=True)
        self.n_inner = shape.n_inner
        stacked = _stacked_batches(plans, config.local_cost, layout, shape, self.dim)
        if stacked is not None:
            batches, peak = stacked
        else:
            local = [local_costs(config.local_cost, ps.costs) for ps in plans]
            batches = []
            for gs in shape.groups:
                batch = PlanBatch.build(plans[gs.a : gs.b], local[gs.a : gs.b], layout)
                batches.append((batch, batch.flat_idx - gs.batch_off))
            peak = max(float(np.abs(p.val).max()) for p in plans)
        ext, ext_prev = np.zeros((self.u, self.width)), np.zeros((self.u, self.width))
        ext_prev[:, : self.dim] = np.nan
        self.groups = [_Group(gs, batch, cols, self.dim, self.width, ext[gs.a : gs.b], ext_prev[gs.a : gs.b])
                       for gs, (batch, cols) in zip(shape.groups, batches)]
        bound = self.dim * (2.0 * self.u * peak + float(np.abs(self.goal).max(initial=0.0))) ** 2
        # rmse and sqr rise with the squared error: while squared errors are exact integers that
        # stay distinct through /D and sqrt, comparing them picks the same plans and the same ties
        # rmse and sqr are functions of the squared error alone, an exact integer here: it is
        # assembled from per-agent and per-plan parts (any order gives the same integer)
        self.sq_form = self.model.name in ("rmse", "sqr") and bound < _SHORTCUT_LIMIT
        self.shortcut = self.sq_form and not self.weighted
        # reference arithmetic outside rmse/sqr: near ties are recomputed in the reference's order
        self.refine = not self.model.integral and not self.sq_form
        for gs, gr in zip(shape.groups, self.groups):  # (Σp² − 2Σg·p)/2 per plan, folded once
            gr.half_plan_sq = 0.5 * (gr.batch.s2 - 2.0 * gr.batch.sw)
            gr.weights = (Weights.of(self.alpha[gr.a : gr.b], self.beta[gr.a : gr.b]) if self.weighted
                          else gs.zero_weights)
        self.G_wide = np.zeros(self.width)  # G, then zeros: as wide as a row (refreshed each iteration)
        self.goal_wide = np.zeros(self.width)
        self.goal_wide[: self.dim] = self.goal
        # columns: 1, g, G (G refreshed each iteration); rows past D are zero, so whole rows of the
        # children's changes multiply it (see `_children`)
        self.lin_w = np.zeros((self.width, 3))
        self.G_minus_g = np.zeros(self.width)
        self.lin_w[: self.dim, 0] = 1.0
        self.lin_w[: self.dim, 1] = self.goal
        self.n_fresh, self.n_full, self.all_kept, self.path = shape.n_fresh, shape.n_full, shape.all_kept, shape.path

    on_iteration = None  # hook: (run, iteration, G, gd, gq) -> bytes sent, for byte accounting

    def run(self) -> EposResult:
        t0 = time.perf_counter()
        u, D, W, k, model = self.u, self.dim, self.width, self.k, self.model
        # rows of (response | scratch | Σ local | Σ local²): held[c] as c's parent holds it,
        # new[c] as c sent it this iteration, agg[p] over p's held children; row u is the zero
        # "missing child". Every row of new and every inner row of agg is rewritten each
        # iteration, so buffers rotate: this iteration's new, patched where subtrees revert,
        # becomes the next iteration's held. Leaves' agg rows stay zero.
        held, spare = np.zeros((u + 1, W)), np.zeros((u + 1, W))
        agg, prev_agg = np.zeros((u, W)), np.zeros((u, W))
        sel = np.full(u, -1, dtype=np.int64)
        appr_ext = np.ones(u * k + 1, dtype=bool)  # approvals, plus the True used as path padding
        approvals = appr_ext[: u * k].reshape(u, k)
        G = np.zeros(D)
        G_last = None
        gd = gq = 0.0
        res = EposResult(engine="fast")
        history: tuple[list, list, list, list] = ([], [], [], [])  # G, Σ local, Σ local², selections
        stop = StopRule(self.cfg, model)
        for it in range(self.cfg.iterations):
            fresh = it == 0
            self.G, self.G_ref = G, None  # G_ref: G's cost in the reference's arithmetic, when needed
            self.G_same = G_last is not None and bool(np.array_equal(G, G_last))
            G_last = G
            self.G_wide[:D] = G
            self.G_moments = None  # (ΣG, ‖G‖², Σg·G), when a leaf group needs them
            n = self.n_fresh if fresh else self.n_full
            prev_sel = sel.copy()
            held_prev, new = held, spare
            self.held_now = held_prev
            agg, prev_agg = prev_agg, agg
            if self.sq_form:
                r, gm = self.G_minus_g[:D], None
                np.subtract(G, self.goal, out=r)
                self.sq_G = float(np.einsum("i,i->", r, r))  # ‖G − g‖²
            else:
                self.lin_w[:D, 2] = G
                gm = self.G_moments = (G.sum(), float(G @ G), float(G @ self.goal))
            for gr in self.groups:
                if gr.inner:
                    take = self._children(gr, held_prev, new, agg, prev_agg, gm, gd, gq, n, fresh)
                    approvals[gr.a : gr.b] = take
                self._plans(gr, G, held_prev, agg, prev_agg, gd, gq, prev_sel, n, sel, new)
            # top-down: the root's response is global; subtrees not approved all the way revert
            G, gd, gq = new[0, :D].copy(), float(new[0, D + 1]), float(new[0, D + 2])
            final = stop.is_final(it, G)
            kept = self.all_kept if fresh else appr_ext[self.path].all(axis=1)
            res.messages += 2 * (u - 1)
            if self.on_iteration is not None:  # before the reverts overwrite what was sent
                self.kept_last, self.new, self.n_sent, self.final, self.sel_sent = kept, new, n, final, sel
                res.bytes += self.on_iteration(self, it, G, gd, gq)
            held, spare = new, held_prev
            if not fresh:
                rev = (~kept).nonzero()[0]
                if rev.size:
                    held[rev], sel[rev] = held_prev[rev], prev_sel[rev]
                    # a leaf's agg row is zero in both buffers: only nodes with children revert it
                    inner = rev[: np.searchsorted(rev, self.n_inner)]
                    agg[inner] = prev_agg[inner]
            for store, value in zip(history, (G, gd, gq, sel[self.problem_order].tolist())):
                store.append(value)
            if final:
                break
        res.record_all(model, *history[:3], u, history[3])
        res.wall_s = time.perf_counter() - t0
        return res

    def _children(self, gr: _Group, held_prev, new, agg, prev_agg, gm, gd, gq, n, fresh) -> np.ndarray:
        """Accept or keep each child's new response; fills agg for the group; returns the flags.

        `kernels.children_objective` and `accept_children`, with each combination's response
        G_prev − Σ prev + Σ combination rewritten as G_prev + Σ_{j∈S} d_j (exact integers).
        """
        D, k = self.dim, self.k
        if gr.full:
            B = gr.b - gr.a
            nc = new[gr.c0 : gr.c1].reshape(B, k, -1)
            pc = held_prev[gr.c0 : gr.c1].reshape(B, k, -1)
        else:
            nc, pc = new[gr.ch], held_prev[gr.ch]
        if fresh:
            take = gr.has
            vec = nc[:, :, :D].sum(axis=1)
        else:
            # zero for a missing or unchanged child; whole rows, zeroed past D (contiguous operands:
            # elementwise operations on [:, :D] slices run 3–4× slower), so d's products and sums
            # over rows are those over its first D columns (exact integers either way)
            d = nc - pc
            d[:, :, D:] = 0.0
            if not self.weighted and not d.any():
                # no child changed: every combination is the same response, so each node's valid
                # combinations tie exactly in either arithmetic (and draw as the reference draws)
                choice = reservoir_argmin_rows(gr.combo_pad, self.bank, gr.pos)
                return self._accept(gr, accepted_children(choice, k, gr.has), nc, pc, d, agg, prev_agg, False, None)
            # exact integer dot products (any order, the same integer), so BLAS's matmul gives
            # einsum's bits at less cost
            gram = np.matmul(d, d.transpose(0, 2, 1))
            quad = np.add.reduce((self.bits @ gram) * self.bits, axis=-1)  # (B, C): bᵀ·Gram·b
            if self.sq_form:
                obj = quad + 2.0 * ((d @ self.G_minus_g) @ self.bits.T)
                if not self.shortcut:  # the cost itself: ‖x − g‖² = ‖G − g‖² + 2⟨G − g, Σd⟩ + ‖Σd‖²
                    obj = self._from_sq(obj + self.sq_G)
                # else ‖x − g‖² less what every combination shares: same order, same ties
            else:
                lc = self.bits @ (d @ self.lin_w)  # (B, C, 3): Σ, Σg·, ΣG· of each combination
                s1, s2 = gm[0] + lc[:, :, 0], gm[1] + 2.0 * lc[:, :, 2] + quad
                obj = self.model.from_moments(s1, s2, gm[2] + lc[:, :, 1])
            g = obj
            if self.weighted:
                obj = self._weigh_combinations(gr, g, nc, pc, gd, gq, n)
            obj = obj + gr.combo_pad
            if self.refine:
                obj = self._refine(obj, g, lambda bs, cs: self._combination_costs(d, gram, s1, s2, bs, cs),
                                   lambda g2: self._weigh_combinations(gr, g2, nc, pc, gd, gq, n) + gr.combo_pad
                                   if self.weighted else g2 + gr.combo_pad)
            choice = reservoir_argmin_rows(obj, self.bank, gr.pos)
            take = accepted_children(choice, k, gr.has)
        return self._accept(gr, take, nc, pc, None if fresh else d, agg, prev_agg, fresh, vec if fresh else None)

    def _accept(self, gr: _Group, take, nc, pc, d, agg, prev_agg, fresh, vec) -> np.ndarray:
        """`kernels.accept_children` for the group: fills agg (A and its local sums); returns take."""
        D, k = self.dim, self.k
        mine = agg[gr.a : gr.b]
        if fresh:
            mine[:, :D] = vec
        else:  # A = A_prev + Σ of the accepted changes (exact integers)
            # whole rows: d is zero past D, and the local sums past D are overwritten below
            np.add(prev_agg[gr.a : gr.b], (take[:, None, :].astype(np.float64) @ d)[:, 0, :], out=mine)
        # the local-cost sums are real: added child by child, as the cores add them
        chosen = np.where(take[:, :, None], nc[:, :, D + 1 :], pc[:, :, D + 1 :])  # (B, k, 2)
        acc = chosen[:, 0]
        for j in range(1, k):
            acc = acc + chosen[:, j]
        mine[:, D + 1 :] = acc
        return take

    def _combination_costs(self, d, gram, s1, s2, bs, cs) -> np.ndarray:
        """Reference-arithmetic global costs of combinations cs of nodes bs.

        A combination's response is G + Σ_{j∈S} d_j (exact integers: the very vector the
        reference forms as G − Σ prev + Σ combination). Combinations that differ only in
        children whose response did not change (d_j = 0) are the same vector, so each distinct
        one is computed once, and G itself once an iteration.
        """
        k, C = self.k, self.bits.shape[0]
        live = (np.einsum("bjj->bj", gram) > 0) @ (1 << np.arange(k))  # bit j: child j changed
        canon = cs & live[bs]
        out = np.empty(bs.size)
        kept = canon == 0  # takes no change that matters: the response is G
        if kept.any():
            if self.G_ref is None:
                at = bs[kept][0]
                self.G_ref = float(self._reference_costs(self.G[None].copy(), s1[at, :1], s2[at, :1])[0])
            out[kept] = self.G_ref
        rest = (~kept).nonzero()[0]
        if rest.size:
            uniq, inv = _unique(bs[rest] * C + canon[rest], (int(bs.max()) + 1) * C)
            ub, uc = uniq // C, uniq % C
            x = np.einsum("mk,mkd->md", self.bits[uc], d[ub][:, :, : self.dim])
            x += self.G
            out[rest] = self._reference_costs(x, s1[ub, uc], s2[ub, uc])[inv]
        return out

    def _plan_costs(self, gr: _Group, s1, s2, bs: np.ndarray, ls: np.ndarray) -> np.ndarray:
        """Reference-arithmetic global costs of plans ls of agents bs, from the group's cache
        where the agent's base is unchanged since they were computed."""
        vals = gr.cache_vals[bs, ls]  # (`_plans` has cleared the rows whose base changed)
        todo = np.isnan(vals).nonzero()[0]
        if todo.size:
            tb, tl = bs[todo], ls[todo]
            if self.model.name == "var":
                new = self._plan_variances(gr, tb, tl, s1[tb, tl])
            else:
                new = self._reference_costs(self._plan_vectors(gr, tb, tl), s1[tb, tl], s2[tb, tl])
            vals[todo] = new
            gr.cache_vals[tb, tl] = new
        return vals

    def _plan_variances(self, gr: _Group, bs: np.ndarray, ls: np.ndarray, s1: np.ndarray) -> np.ndarray:
        """The reference's var of plans ls of agents bs on their bases.

        `_java_var` sums (x_i − μ)² left to right, μ = Σx / D (Σx is exact: the moments'). Each
        candidate's terms are its base's (base_i − μ)² with its plan's few entries replaced by
        (base_i + p_i − μ)², each computed as the reference computes it (x_i is an exact integer
        either way), so the plan is never added to the whole row. More than a few candidates are
        laid out dims-first from the start: each agent's base transposed once and repeated for
        its candidates (contiguous when bs is nondecreasing, as `nonzero` gives it), which spares
        transposing every candidate's row. (Forming the terms once per agent and μ instead costs
        more than it saves: a decision's candidates are a few dozen, of a few agents each.)
        """
        batch, D, n, m = gr.batch, self.dim, float(self.dim), bs.size
        means = s1 / n
        cols = gr.local_idx[bs, ls]  # (M, K), padded with D
        x = self._base_at(gr, bs, cols) + (1.0 if batch.val is None else batch.val[bs, ls])
        x -= means[:, None]
        x *= x
        if m <= max(_SCAN_ROWS, 1) or not (bs[1:] >= bs[:-1]).all():  # (any order: row by row)
            terms = self._base_rows(gr, bs)  # a copy, with the scratch column D, where padding lands
            terms -= means[:, None]
            terms *= terms
            terms[np.arange(m)[:, None], cols] = x
            return _left_to_right(terms[:, :D]) / n
        counts = np.bincount(bs)
        agents = counts.nonzero()[0]
        terms = np.repeat(np.ascontiguousarray(self._base_rows(gr, agents).T), counts[agents], axis=1)  # (D + 1, M)
        terms -= means
        terms *= terms
        terms[cols, np.arange(m)[:, None]] = x
        return _top_to_bottom(terms[:D]) / n

    def _base_rows(self, gr: _Group, idx: np.ndarray) -> np.ndarray:
        """Rows idx of the group's bases with their scratch column (0), (len, D + 1): a copy."""
        if gr.lazy:  # G − the held plan's vector: the same operation as the materialised base's
            return self.G_wide[: self.dim + 1] - self.held_now[gr.a + idx, : self.dim + 1]
        return gr.ext[idx, : self.dim + 1]

    def _base_at(self, gr: _Group, bs: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Entries cols (M, K) of the bases of agents bs (M,); column D reads as 0."""
        if gr.lazy:
            return self.G_wide[cols] - self.held_now[(gr.a + bs)[:, None], cols]
        return gr.ext[bs[:, None], cols]

    def _leaf_moments(self, gr: _Group):
        """Σbase, Σbase² and Σg·base of a lazy leaf group's bases G − o (o its held plan's
        vector): ΣG − Σo, ‖G‖² − 2·G·o + Σo², Σg·G − Σg·o, from G's moments and the held plan's
        (exact integers, so equal to the sums over the formed bases)."""
        if self.G_moments is None:
            G = self.G
            self.G_moments = (G.sum(), float(G @ G), float(G @ self.goal))
        g1, g2, gg = self.G_moments
        batch, rows, h = gr.batch, gr.rows, gr.hsel
        at = self.G_wide[gr.local_idx[rows, h]]  # G at the held plan's entries (padding: 0)
        go = np.add.reduce(at if batch.val is None else at * batch.val[rows, h], axis=1)
        b1 = g1 - batch.s1[rows, h]
        b2 = g2 - 2.0 * go + batch.s2[rows, h]
        bg = None if self.model.goal is None else gg - batch.sw[rows, h]
        return b1, b2, bg

    def _plan_vectors(self, gr: _Group, bs: np.ndarray, ls: np.ndarray) -> np.ndarray:
        """The responses base + p of plans ls of agents bs, one a row (M, D); exact integers."""
        batch, D = gr.batch, self.dim
        x = self._base_rows(gr, bs)  # the base and its scratch column (padding lands there): a copy
        cols = gr.local_idx[bs, ls]  # (M, K), padded with D
        x[np.arange(bs.size)[:, None], cols] += 1.0 if batch.val is None else batch.val[bs, ls]
        return x[:, :D]

    def _reference_costs(self, x: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """`GlobalCost.direct` of integer responses x (M, D), the caller's to overwrite, given
        their Σx and Σx².

        The reference's left-to-right Σx and Σx² of integers below 2^52 are exact, so they are
        the moments' exact integers, and the passes that would recompute them are skipped; every
        other operation is `direct`'s, in its order, and every sum is left to right.
        """
        model, n = self.model, float(self.dim)
        if model.name == "rss":
            t = x / (np.sqrt(s2) + _EPS)[:, None]
            t -= model.goal_unit
            t *= t
            return _left_to_right(t)
        mean = s1 / n
        if model.name == "var":
            x -= mean[:, None]
            x *= x
            return _left_to_right(x) / n
        c = x - mean[:, None]
        std = np.sqrt(_left_to_right(c * c) / n)
        if model.name == "xcorr":
            c *= model.goal_centred
            return -1.0 * (_left_to_right(c) / (n * model.goal_std * std + _EPS))
        if model.name != "epos-rmse":
            raise ValueError(f"no reference recomputation for {model.name}")
        t = model.goal_centred * (std / (model.goal_std + _EPS))[:, None] + mean[:, None]
        t -= x
        t *= t
        return np.sqrt(_left_to_right(t) / n)

    def _refine(self, obj: np.ndarray, g: np.ndarray, costs, weigh_again) -> np.ndarray:
        """The objective with every near tie of the argmin's scan in the reference's arithmetic.

        `obj` (B, M) is the moment-form objective (padding +inf), `g` the global costs it came
        from; `costs(bs, ms)` gives those candidates' reference-arithmetic global costs,
        `weigh_again(g)` the objective of global costs g. Recomputed: every candidate within the
        band of the running minimum before it (a near tie), and every earlier candidate within
        that band (the running minimum it is compared with in the reference's arithmetic is one
        of them). Any other candidate is above or below its running minimum by more than the
        band in both arithmetics, so it compares the same way with or without recomputation.
        """
        # the first candidate of a row is finite and padding (+inf) only ends a row, so every
        # running minimum is finite: the first column's NaN and padding compare False below
        prior = np.empty_like(obj)
        prior[:, 0] = np.nan
        np.minimum.accumulate(obj[:, :-1], axis=1, out=prior[:, 1:])
        band = np.abs(prior)
        band += 1.0
        band *= _NEAR_TIE
        near = np.abs(obj - prior) <= band
        if not near.any():
            return obj
        reach = np.where(near, prior + band, -np.inf)
        later = np.maximum.accumulate(reach[:, ::-1], axis=1)  # column t: the highest reach at or after −1 − t
        need = near
        need[:, :-1] |= obj[:, :-1] <= later[:, -2::-1]  # within the reach of a later near tie
        bs, ms = need.nonzero()
        g = np.array(g, dtype=np.float64)  # own copy: g may be a view the caller keeps
        g[bs, ms] = costs(bs, ms)
        return weigh_again(g)

    def _from_sq(self, sq: np.ndarray) -> np.ndarray:
        """rmse or sqr from an exact squared error, as `GlobalCost.from_moments` computes them."""
        if self.model.name == "sqr":
            return sq
        sq /= float(self.dim)
        return np.sqrt(sq, out=sq)

    def _weigh_combinations(self, gr, obj, nc, pc, gd, gq, n):
        D = self.dim
        local = combination_local_sums(np.array([gd, gq]), pc[:, :, D + 1 :], nc[:, :, D + 1 :])
        return weigh(obj, local, n[gr.pos], gr.weights)

    def _plans(self, gr: _Group, G, held_prev, agg, prev_agg, gd, gq, prev_sel, n, sel, new) -> None:
        """`kernels.plan_objective` and `subtree_response` for the group, from moments and gathers."""
        a, b, batch, rows, D = gr.a, gr.b, gr.batch, gr.rows, self.dim
        mine = agg[a:b]
        # a leaf's base is G − its held plan's vector (held_prev's row is that vector, zero past
        # D): after the first iteration leaves never form it whole; their moments come from G's
        # and the held plan's, and the few rows a recomputation needs are formed on demand
        # (`_base_rows`). Their base is as last time when G and the held plan index are (a plan
        # index that changed to an equal vector only costs a recomputation).
        gr.lazy = not gr.inner and prev_sel[a] >= 0
        if gr.lazy:
            hsel = prev_sel[a:b]
            moved = rows if gr.hsel is None or not self.G_same else (hsel != gr.hsel).nonzero()[0]
            gr.hsel = hsel
            ext = base = None
        else:
            gr.ext, gr.ext_prev = gr.ext_prev, gr.ext
            ext = gr.ext
            base = ext[:, :D]
            # G − own_prev − A_prev, exactly, over whole rows: this numpy runs elementwise operations on
            # the [:, :D] slices of W-wide rows 3–4× slower than on contiguous blocks; the columns past
            # D (scratch, local sums) come out as garbage and are zeroed, so whole rows compare as bases
            np.subtract(self.G_wide, held_prev[a:b], out=ext)
            if gr.inner:
                ext += mine
            ext[:, D:] = 0.0
            moved = _any(ext != gr.ext_prev, axis=1).nonzero()[0]  # the agents whose base changed
        if moved.size:
            gr.cache_vals[moved] = np.nan
        if not self.weighted and gr.obj is not None and not moved.size:
            # unweighted, a plan's objective is a function of base + plan alone: every base as
            # last time (a converged tree), every objective as last time, recomputations included
            obj = gr.obj
        else:
            obj = self._plan_objective(gr, base, ext, held_prev, mine, prev_agg, gd, gq, prev_sel, n)
            if not self.weighted:
                gr.obj = obj
        chosen = reservoir_argmin_rows(obj, self.bank, gr.pos)
        sel[a:b] = chosen
        out = new[a:b]
        out[...] = mine  # whole rows (contiguous, faster than [:, :D]): columns D on are rewritten below
        new.ravel()[gr.scatter_idx[rows, chosen]] += 1.0 if batch.val is None else batch.val[rows, chosen]
        out[:, D] = 0.0  # the scratch column the padding dirtied: whole rows then compare as responses
        np.add(mine[:, D + 1 :], batch.local[rows, chosen], out=out[:, D + 1 :])  # as `kernels.subtree_response`

    def _plan_objective(self, gr: _Group, base, ext, held_prev, mine, prev_agg, gd, gq, prev_sel, n) -> np.ndarray:
        """The group's objective of every own plan on its base: (B, L), +inf on padding."""
        a, b, batch, D = gr.a, gr.b, gr.batch, self.dim
        if gr.lazy:  # base = G − held plan, at each plan's entries (padding: column D, 0 in both)
            gathered = self.G_wide[gr.local_idx] - self.held_now.ravel()[gr.scatter_idx]
        else:
            gathered = ext.ravel()[gr.gather_idx]
        dots = np.add.reduce(gathered if batch.val is None else gathered * batch.val, axis=-1)
        if self.shortcut:
            # ‖base + p − g‖² = (‖base‖² − 2Σg·base + ‖g‖²) + 2·(Σbase·p + (Σp² − 2Σg·p)/2): the
            # bracket is the same for all of an agent's plans, so the rest orders them, ties included
            obj = dots + gr.half_plan_sq
        else:
            if gr.lazy:
                b1, b2, bg = self._leaf_moments(gr)
            else:
                # whole rows (zero past D): exact integer sums either way, contiguous operands faster
                b2 = np.einsum("ij,ij->i", ext, ext)
                # Σg·base; var has no goal (and ignores Σg·x): one pass over the bases saved (einsum:
                # faster than @ here)
                bg = None if self.model.goal is None else np.einsum("ij,j->i", ext, self.goal_wide)
            if self.sq_form:
                dots += gr.half_plan_sq
                dots *= 2.0
                dots += (b2 - 2.0 * bg + self.model.gg)[:, None]
                obj = self._from_sq(dots)
            else:
                if not gr.lazy:
                    b1 = np.add.reduce(ext, axis=1)
                s1, s2 = b1[:, None] + batch.s1, b2[:, None] + 2.0 * dots + batch.s2
                obj = self.model.from_moments(s1, s2, batch.sw if bg is None else bg[:, None] + batch.sw)
            g = obj
            local = None
            if self.weighted:
                local = plan_local_sums(batch, prev_sel[a:b], np.array([gd, gq]), prev_agg[a:b, D + 1 :],
                                        mine[:, D + 1 :])
                obj = weigh(obj, local, n[a:b], gr.weights)
            if self.refine:
                def weigh_again(g2, local=local):
                    out = weigh(g2, local, n[a:b], gr.weights) if local is not None else g2
                    return out if batch.valid is None else np.where(batch.valid, out, np.inf)
                obj = self._refine(obj if batch.valid is None else np.where(batch.valid, obj, np.inf), g,
                                   lambda bs, ls: self._plan_costs(gr, s1, s2, bs, ls), weigh_again)
        if batch.valid is not None:
            obj = np.where(batch.valid, obj, np.inf)
        return obj
