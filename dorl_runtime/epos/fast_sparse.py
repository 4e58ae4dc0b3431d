"""The fast path for integer problems (sparse integer plans, integer goal: the drones' case).

Agents decide from moments of the candidate responses (`GlobalCost.from_moments`), and with
integer responses every moment is an exact integer: summing them in another order, or through a
matrix product, yields the same bits. That freedom is what this path uses:

- a node's 2^k child combinations are G + Σ_{j∈S} d_j with d_j = new_j − prev_j, so their moments
  come from one small Gram matrix of the d_j and their products with G, g and 1;
- the own plans on x = base + p need Σbase·p, one gather over each plan's few ones;
- base = G − (own previous subtree response) + A, because own_prev + A_prev is exactly the
  subtree response the agent had;
- leaves need nothing from this iteration, so all of them decide in one batch up front.

The local-cost sums are real numbers, so they are computed in the cores' order. The result is
the cores' result to the bit (tests compare them).
"""

from __future__ import annotations

import time

import numpy as np

from dorl_runtime.epos.costs import GlobalCost, local_costs, objective
from dorl_runtime.epos.kernels import PlanBatch, combination_bits, reservoir_argmin_rows
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult
from dorl_runtime.epos.rng import JavaRandomBank, agent_seed
from dorl_runtime.epos.tree import order_members

_SHORTCUT_LIMIT = float(2**40)  # squared errors below this stay distinct through /D and sqrt


class _Group:
    """Static tables of one decision group (agents that decide together)."""

    def __init__(self, pos: np.ndarray, batch: PlanBatch, tree, k: int, dim: int, n_combos: int) -> None:
        u = tree.size
        self.pos = pos
        self.batch = batch
        self.rows = np.arange(pos.size)
        self.ch = tree.children[pos]  # (B, k), u where a child is missing
        self.has = np.arange(k)[None, :] < tree.n_children[pos][:, None]
        self.real_ch = self.ch[self.has]
        self.inner = bool(self.has.any())
        # +inf on combinations that would take a missing child's response
        self.combo_pad = np.where(np.arange(n_combos)[None, :] < (1 << tree.n_children[pos])[:, None], 0.0, np.inf)
        self.ext = np.zeros((pos.size, dim + 1))  # base with the zero slot that padding points at
        self.del_u = u


class SparseRun:
    def __init__(self, problem: EposProblem, config: EposConfig) -> None:
        from dorl_runtime.epos.fast import Tree  # shared tree tables

        self.cfg = config
        self.model: GlobalCost = problem.model(config)
        if not self.model.integral:
            raise ValueError("the sparse fast path needs an integer problem")
        self.order = order_members(problem.ids)
        index_of = {aid: i for i, aid in enumerate(problem.ids)}
        self.pidx = np.array([index_of[a] for a in self.order])
        self.u, self.dim, self.k = problem.agents, problem.dim, config.children
        self.tree = Tree(self.u, self.k)
        plans = [problem.plans[i] for i in self.pidx]
        local = [local_costs(config.local_cost, ps.costs) for ps in plans]
        alpha, beta = config.weights(self.u)
        self.alpha, self.beta = alpha[self.pidx], beta[self.pidx]
        self.weighted = bool(np.any(self.alpha > 0) or np.any(self.beta > 0))
        self.bank = JavaRandomBank([agent_seed(config.seed, a) for a in self.order])
        goal = self.model.goal if self.model.goal is not None else np.zeros(self.dim)
        self.goal = goal
        self.shortcut = not self.weighted and self.model.name in ("rmse", "sqr")
        # decision groups: all leaves first (they need nothing from this iteration), then the
        # inner nodes depth by depth, deepest first
        inner = self.tree.n_children > 0
        groups = [np.flatnonzero(~inner)]
        for lvl in reversed(self.tree.levels):
            g = lvl[inner[lvl]]
            if g.size:
                groups.append(g)
        self.bits = combination_bits(self.k).astype(np.float64)  # (C, k)
        self.groups = [
            _Group(g, PlanBatch.build([plans[p] for p in g], [local[p] for p in g], self.model),
                   self.tree, self.k, self.dim, self.bits.shape[0])
            for g in groups if g.size
        ]
        if self.shortcut:
            # rmse and sqr rise with the squared error, so while squared errors are exact integers
            # that stay distinct through /D and sqrt, comparing them picks the same plans and ties
            peak = sum(float(np.abs(b.val if b.val is not None else 1.0).max()) * int(b.flat_idx.shape[2])
                       for b in (gr.batch for gr in self.groups))
            bound = self.dim * (peak + float(np.abs(goal).max(initial=0.0))) ** 2
            self.shortcut = bound < _SHORTCUT_LIMIT
            for gr in self.groups:  # Σp² − 2Σg·p per plan, folded once
                gr.plan_sq = gr.batch.s2 - 2.0 * gr.batch.sw
        self.lin_w = np.zeros((self.dim, 3))  # columns: 1, g, G (G refreshed each iteration)
        self.lin_w[:, 0] = 1.0
        self.lin_w[:, 1] = goal
        self.slots = np.arange(self.k)[None, :]
        self.n_fresh = self.tree.subtree.astype(np.float64)
        self.n_full = np.full(self.u, float(self.u))
        self.all_kept = np.ones(self.u, dtype=bool)
        self.problem_order = np.argsort(self.pidx)
        # path[p]: flat indices of the approvals on the way from the root down to p (a subtree is
        # kept only if every one of them approved), padded with the always-True last entry
        depth = len(self.tree.levels)
        self.path = np.full((self.u, max(depth - 1, 1)), self.u * self.k, dtype=np.int64)
        for p in range(1, self.u):
            q, j = p, 0
            while q > 0:
                self.path[p, j] = self.tree.parent[q] * self.k + self.tree.slot[q]
                q, j = int(self.tree.parent[q]), j + 1

    def run(self) -> EposResult:
        t0 = time.perf_counter()
        u, dim, k, tree, model = self.u, self.dim, self.k, self.tree, self.model
        D, Q = dim, dim + 1  # columns of the local-cost sum and sum of squares beside each vector
        # rows of (response | Σ local | Σ local²): held[c] as c's parent holds it, new[c] as c sent
        # it, agg[p] = Σ over p's held children; row u of held/new is the zero "missing child"
        held = np.zeros((u + 1, dim + 2))
        new = np.zeros((u + 1, dim + 2))
        agg = np.zeros((u, dim + 2))
        sel = np.full(u, -1, dtype=np.int64)
        appr_ext = np.ones(u * k + 1, dtype=bool)  # approvals, plus one True for path padding
        approvals = appr_ext[: u * k].reshape(u, k)
        G = np.zeros(dim)
        gd = gq = 0.0
        res = EposResult(engine="fast")
        last_cost, unchanged = None, 0
        for it in range(self.cfg.iterations):
            fresh = it == 0
            n = self.n_fresh if fresh else self.n_full
            prev_sel, prev_agg, held_prev = sel.copy(), agg, held.copy()
            agg = np.zeros((u, dim + 2))
            self.lin_w[:, 2] = G
            gm = (G.sum(), float(G @ G), float(G @ self.goal))
            for gr in self.groups:
                g, ch = gr.pos, gr.ch
                if gr.inner:  # accept or keep each child's new response
                    if fresh:
                        take = gr.has
                        held[gr.real_ch] = new[gr.real_ch]
                    else:
                        take = self._combinations(gr, held_prev, new, gm, gd, gq, n)
                        held[gr.real_ch] = np.where(take[gr.has][:, None], new[gr.real_ch], held_prev[gr.real_ch])
                    approvals[g] = take
                    acc = held[ch[:, 0]]
                    for j in range(1, k):  # children in order: the cores' order for the real sums
                        acc = acc + held[ch[:, j]]
                    agg[g] = acc
                self._plans(gr, G, held_prev, agg, prev_agg, gd, gq, prev_sel, n, sel, new)
            # top-down: the root's response is global; rejected subtrees revert
            G, gd, gq = new[0, :D].copy(), float(new[0, D]), float(new[0, Q])
            held[0] = new[0]
            final = it + 1 >= self.cfg.iterations
            if not final and self.cfg.converge_after is not None:
                cost = float(model(G))
                unchanged = unchanged + 1 if cost == last_cost else 0
                last_cost = cost
                final = unchanged >= self.cfg.converge_after
            kept = self.all_kept if fresh else appr_ext[self.path].all(axis=1)
            if not fresh:
                rev = np.flatnonzero(~kept)
                if rev.size:
                    sel[rev], agg[rev], held[rev] = prev_sel[rev], prev_agg[rev], held_prev[rev]
            self.kept_last, self.new, self.n_sent, self.final = kept, new, n, final
            res.messages += 2 * (u - 1)
            if self.on_iteration is not None:
                res.bytes += self.on_iteration(self, it, G, gd, gq)
            res.record(model, G, gd, gq, u, sel[self.problem_order].tolist())
            if final:
                break
        res.wall_s = time.perf_counter() - t0
        return res

    on_iteration = None  # hook: (run, iteration, G, gd, gq) -> bytes sent, for byte accounting

    def _combinations(self, gr: _Group, held_prev, new, gm, gd, gq, n):
        g, ch, k, D = gr.pos, gr.ch, self.k, self.dim
        nc, pc = new[ch], held_prev[ch]  # (B, k, D + 2)
        d = nc[:, :, :D] - pc[:, :, :D]  # zero for a missing or unchanged child
        lin = d @ self.lin_w  # (B, k, 3): Σd, Σg·d, ΣG·d
        quad = ((self.bits @ (d @ d.transpose(0, 2, 1))) * self.bits).sum(axis=-1)  # (B, C): bᵀ·Gram·b
        lc = self.bits @ lin  # (B, C, 3)
        s2 = gm[1] + 2.0 * lc[:, :, 2] + quad
        if self.shortcut:
            obj = s2 - 2.0 * (gm[2] + lc[:, :, 1]) + self.model.gg
        else:
            obj = self.model.from_moments(gm[0] + lc[:, :, 0], s2, gm[2] + lc[:, :, 1])
        if self.weighted:
            others_d, others_q = np.full(g.size, gd), np.full(g.size, gq)
            combo_d, combo_q = np.zeros((g.size, self.bits.shape[0])), np.zeros((g.size, self.bits.shape[0]))
            for j in range(k):  # the cores' order: G's sums minus each previous, then the combination
                others_d -= pc[:, j, D]
                others_q -= pc[:, j, D + 1]
                on = self.bits[None, :, j] > 0
                combo_d += np.where(on, nc[:, j, D][:, None], pc[:, j, D][:, None])
                combo_q += np.where(on, nc[:, j, D + 1][:, None], pc[:, j, D + 1][:, None])
            obj = objective(obj, others_d[:, None] + combo_d, others_q[:, None] + combo_q,
                            n[g][:, None], self.alpha[g][:, None], self.beta[g][:, None])
        choice = reservoir_argmin_rows(obj + gr.combo_pad, self.bank, g)
        return ((choice[:, None] >> self.slots) & 1).astype(bool) & gr.has

    def _plans(self, gr: _Group, G, held_prev, agg, prev_agg, gd, gq, prev_sel, n, sel, new) -> None:
        g, batch, rows, ext, D = gr.pos, gr.batch, gr.rows, gr.ext, self.dim
        mine = agg[g]
        base = G - held_prev[g, :D]  # G − own_prev − A_prev, exactly
        base += mine[:, :D]
        ext[:, :D] = base
        ext[:, D] = 0.0
        gathered = ext.ravel()[batch.flat_idx]
        dots = gathered.sum(axis=-1) if batch.val is None else (gathered * batch.val).sum(axis=-1)
        b2 = (base * base).sum(axis=1)
        bg = base @ self.goal
        if self.shortcut:
            obj = (b2 - 2.0 * bg)[:, None] + 2.0 * dots + gr.plan_sq
        else:
            b1 = base.sum(axis=1)
            obj = self.model.from_moments(b1[:, None] + batch.s1, b2[:, None] + 2.0 * dots + batch.s2,
                                          bg[:, None] + batch.sw)
            if self.weighted:
                prev = prev_sel[g]
                prev_own = np.where(prev >= 0, batch.local[rows, np.maximum(prev, 0)], 0.0)
                cur_d = gd - prev_agg[g, D] + mine[:, D] - prev_own
                cur_q = gq - prev_agg[g, D + 1] + mine[:, D + 1] - prev_own * prev_own
                loc = batch.local
                obj = objective(obj, cur_d[:, None] + loc, cur_q[:, None] + loc * loc,
                                n[g][:, None], self.alpha[g][:, None], self.beta[g][:, None])
        if batch.valid is not None:
            obj = np.where(batch.valid, obj, np.inf)
        chosen = reservoir_argmin_rows(obj, self.bank, g)
        sel[g] = chosen
        ext[:, :D] = mine[:, :D]
        ext.ravel()[batch.flat_idx[rows, chosen]] += 1.0 if batch.val is None else batch.val[rows, chosen]
        own = batch.local[rows, chosen]
        out = np.empty((g.size, D + 2))
        out[:, :D] = ext[:, :D]
        out[:, D] = mine[:, D] + own
        out[:, D + 1] = mine[:, D + 1] + own * own
        new[g] = out
