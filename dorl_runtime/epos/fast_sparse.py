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

    def run(self) -> EposResult:
        t0 = time.perf_counter()
        u, dim, k, tree, model = self.u, self.dim, self.k, self.tree, self.model
        sel = np.full(u, -1, dtype=np.int64)
        A = np.zeros((u, dim))
        ad, aq = np.zeros(u), np.zeros(u)
        held = np.zeros((u + 1, dim))  # each subtree's response as its parent holds it; row u = 0
        held_d, held_q = np.zeros(u + 1), np.zeros(u + 1)
        new_sub = np.zeros((u + 1, dim))
        new_d, new_q = np.zeros(u + 1), np.zeros(u + 1)
        approvals = np.ones((u, k), dtype=bool)
        G = np.zeros(dim)
        gd = gq = 0.0
        res = EposResult(engine="fast")
        last_cost, unchanged = None, 0
        for it in range(self.cfg.iterations):
            fresh = it == 0
            n = tree.subtree.astype(np.float64) if fresh else np.full(u, float(u))
            prev_sel, prev_A, prev_ad, prev_aq = sel.copy(), A, ad, aq
            held_prev, held_prev_d, held_prev_q = held.copy(), held_d.copy(), held_q.copy()
            A = np.zeros((u, dim))
            ad, aq = np.zeros(u), np.zeros(u)
            self.lin_w[:, 2] = G
            gm = (G.sum(), float(G @ G), float(G @ self.goal))
            for gr in self.groups:
                g, ch = gr.pos, gr.ch
                if gr.inner:  # accept or keep each child's new response
                    if fresh:
                        take = gr.has
                    else:
                        take = self._combinations(gr, held_prev, held_prev_d, held_prev_q, new_sub, new_d, new_q,
                                                  gm, gd, gq, n)
                    approvals[g] = take
                    cs = gr.real_ch
                    if fresh:
                        held[cs], held_d[cs], held_q[cs] = new_sub[cs], new_d[cs], new_q[cs]
                    else:
                        t = take[gr.has]
                        held[cs] = np.where(t[:, None], new_sub[cs], held_prev[cs])
                        held_d[cs] = np.where(t, new_d[cs], held_prev_d[cs])
                        held_q[cs] = np.where(t, new_q[cs], held_prev_q[cs])
                    A[g] = held[ch].sum(axis=1)
                    acc_d, acc_q = held_d[ch[:, 0]], held_q[ch[:, 0]]
                    for j in range(1, k):  # real-valued sums: in the cores' order (0.0 + first is exact)
                        acc_d = acc_d + held_d[ch[:, j]]
                        acc_q = acc_q + held_q[ch[:, j]]
                    ad[g], aq[g] = acc_d, acc_q
                self._plans(gr, G, held_prev, A, gd, gq, prev_sel, prev_ad, prev_aq, ad, aq, n,
                            sel, new_sub, new_d, new_q)
            # top-down: the root's response is global; rejected subtrees revert
            G, gd, gq = new_sub[0].copy(), float(new_d[0]), float(new_q[0])
            held[0], held_d[0], held_q[0] = G, gd, gq
            final = it + 1 >= self.cfg.iterations
            if not final and self.cfg.converge_after is not None:
                cost = float(model(G))
                unchanged = unchanged + 1 if cost == last_cost else 0
                last_cost = cost
                final = unchanged >= self.cfg.converge_after
            if not fresh:
                kept = np.ones(u, dtype=bool)
                for lvl in tree.levels[1:]:
                    par = tree.parent[lvl]
                    kept[lvl] = kept[par] & approvals[par, tree.slot[lvl]]
                rev = np.flatnonzero(~kept)
                if rev.size:
                    sel[rev], A[rev] = prev_sel[rev], prev_A[rev]
                    ad[rev], aq[rev] = prev_ad[rev], prev_aq[rev]
                    held[rev], held_d[rev], held_q[rev] = held_prev[rev], held_prev_d[rev], held_prev_q[rev]
            self.kept_last = kept if not fresh else np.ones(u, dtype=bool)
            self.new_sub, self.new_d, self.new_q, self.n_sent, self.final = new_sub, new_d, new_q, n, final
            res.messages += 2 * (u - 1)
            if self.on_iteration is not None:
                res.bytes += self.on_iteration(self, it, G, gd, gq)
            res.record(model, G, gd, gq, u, [int(s) for s in sel[np.argsort(self.pidx)]])
            if final:
                break
        res.wall_s = time.perf_counter() - t0
        return res

    on_iteration = None  # hook: (run, iteration, G, gd, gq) -> bytes sent, for byte accounting

    def _combinations(self, gr: _Group, held_prev, held_prev_d, held_prev_q, new_sub, new_d, new_q, gm, gd, gq, n):
        g, ch, k = gr.pos, gr.ch, self.k
        d = new_sub[ch] - held_prev[ch]  # (B, k, D); zero for a missing or unchanged child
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
                c = ch[:, j]
                others_d -= held_prev_d[c]
                others_q -= held_prev_q[c]
                on = self.bits[None, :, j] > 0
                combo_d += np.where(on, new_d[c][:, None], held_prev_d[c][:, None])
                combo_q += np.where(on, new_q[c][:, None], held_prev_q[c][:, None])
            obj = objective(obj, others_d[:, None] + combo_d, others_q[:, None] + combo_q,
                            n[g][:, None], self.alpha[g][:, None], self.beta[g][:, None])
        choice = reservoir_argmin_rows(obj + gr.combo_pad, self.bank, g)
        return ((choice[:, None] >> np.arange(k)[None, :]) & 1).astype(bool) & gr.has

    def _plans(self, gr: _Group, G, held_prev, A, gd, gq, prev_sel, prev_ad, prev_aq, ad, aq, n,
               sel, new_sub, new_d, new_q) -> None:
        g, batch, rows, ext, dim = gr.pos, gr.batch, gr.rows, gr.ext, self.dim
        base = G - held_prev[g]  # G − own_prev − A_prev, exactly
        base += A[g]
        ext[:, :dim] = base
        ext[:, dim] = 0.0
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
                cur_d = gd - prev_ad[g] + ad[g] - prev_own
                cur_q = gq - prev_aq[g] + aq[g] - prev_own * prev_own
                loc = batch.local
                obj = objective(obj, cur_d[:, None] + loc, cur_q[:, None] + loc * loc,
                                n[g][:, None], self.alpha[g][:, None], self.beta[g][:, None])
        if batch.valid is not None:
            obj = np.where(batch.valid, obj, np.inf)
        chosen = reservoir_argmin_rows(obj, self.bank, g)
        sel[g] = chosen
        ext[:, :dim] = A[g]
        ext.ravel()[batch.flat_idx[rows, chosen]] += 1.0 if batch.val is None else batch.val[rows, chosen]
        new_sub[g] = ext[:, :dim]
        own = batch.local[rows, chosen]
        new_d[g] = ad[g] + own
        new_q[g] = aq[g] + own * own
