"""The vectorised fast path: the cores' selections, computed level by level without messages.

The tree is walked bottom-up one depth at a time; all agents of a depth decide together in
batched numpy through the same kernels the cores call (`kernels.py`), whose results per agent do
not depend on the batch, and every agent draws ties from its own generator. The top-down phase is
reduced to which subtrees are kept. So for the same problem, config and seed this returns exactly
what `engine.run_cores` returns (a test proves it), at a fraction of the cost.

It counts the 2·(U − 1) messages per iteration the cores would send and, with
`measure_bytes=True`, encodes each of them to report the same byte total.
"""

from __future__ import annotations

import time

import numpy as np

from dorl_runtime.epos import wire
from dorl_runtime.epos.costs import local_costs
from dorl_runtime.epos.kernels import PlanBatch, reservoir_argmin_rows, score_combinations, score_plans
from dorl_runtime.epos.messages import Down, Up
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult
from dorl_runtime.epos.rng import JavaRandomBank, agent_seed
from dorl_runtime.epos.tree import child_positions, depth_levels, order_members

_DENSE_BATCH_ELEMENTS = 1 << 22  # cap on B·L·D floats per dense scoring batch


class Tree:
    def __init__(self, size: int, k: int) -> None:
        self.size = size
        self.children = np.full((size, k), size, dtype=np.int64)  # `size` = the zero row
        self.n_children = np.zeros(size, dtype=np.int64)
        for p in range(size):
            cs = list(child_positions(p, size, k))
            self.children[p, : len(cs)] = cs
            self.n_children[p] = len(cs)
        self.parent = np.array([-1] + [(p - 1) // k for p in range(1, size)], dtype=np.int64)
        self.slot = np.array([-1] + [(p - 1) % k for p in range(1, size)], dtype=np.int64)
        self.levels = [np.arange(r.start, r.stop) for r in depth_levels(size, k)]
        sub = np.ones(size, dtype=np.int64)
        for p in range(size - 1, 0, -1):
            sub[self.parent[p]] += sub[p]
        self.subtree = sub


def run_fast(problem: EposProblem, config: EposConfig, *, measure_bytes: bool = False, run: int = 0) -> EposResult:
    """The cores' result for this problem and config, computed without messages.

    Integer problems (sparse integer plans, integer goal) take the moment-based path of
    `fast_sparse.py`; others the generic batched path below.
    """
    if problem.integral and problem.model(config).integral:
        from dorl_runtime.epos.fast_sparse import SparseRun

        sparse = SparseRun(problem, config)
        if measure_bytes:
            d = problem.dim
            sparse.on_iteration = lambda r, it, G, gd, gq: _count_bytes(
                r.order, r.tree, it, r.n_sent, r.new[:, :d], r.new[:, d + 1], r.new[:, d + 2], r.kept_last, r.final,
                G, gd, gq, run)
        return sparse.run()
    return _run_generic(problem, config, measure_bytes=measure_bytes, run=run)


def _run_generic(problem: EposProblem, config: EposConfig, *, measure_bytes: bool, run: int) -> EposResult:
    t0 = time.perf_counter()
    model = problem.model(config)
    order = order_members(problem.ids)
    index_of = {aid: i for i, aid in enumerate(problem.ids)}
    pidx = np.array([index_of[a] for a in order])  # position -> problem index
    u, dim, k = problem.agents, problem.dim, config.children
    tree = Tree(u, k)
    plans = [problem.plans[i] for i in pidx]
    local = [local_costs(config.local_cost, ps.costs) for ps in plans]
    alpha_all, beta_all = config.weights(u)
    alpha, beta = alpha_all[pidx], beta_all[pidx]
    bank = JavaRandomBank([agent_seed(config.seed, a) for a in order])
    batches = {lvl: _batches(tree.levels[lvl], plans, local, model) for lvl in range(len(tree.levels))}
    combo_bits = np.arange(1 << k)

    # per position; row u is a zero row standing in for missing children
    sel = np.full(u, -1, dtype=np.int64)
    A = np.zeros((u, dim))
    ad, aq = np.zeros(u), np.zeros(u)
    held = np.zeros((u + 1, dim))  # each subtree's response as its parent holds it
    held_d, held_q = np.zeros(u + 1), np.zeros(u + 1)
    new_sub = np.zeros((u + 1, dim))
    new_d, new_q = np.zeros(u + 1), np.zeros(u + 1)
    n = np.zeros(u)
    G = np.zeros(dim)
    gd = gq = 0.0
    approvals = np.ones((u, k), dtype=bool)

    res = EposResult(engine="fast")
    last_cost, unchanged = None, 0
    for it in range(config.iterations):
        fresh = it == 0
        if fresh:
            prev_sel = np.full(u, -1, dtype=np.int64)
            prev_A = np.zeros((u, dim))
            prev_ad, prev_aq = np.zeros(u), np.zeros(u)
            held_prev, held_prev_d, held_prev_q = np.zeros((u + 1, dim)), np.zeros(u + 1), np.zeros(u + 1)
            n = tree.subtree.astype(np.float64)
        else:
            prev_sel, prev_A, prev_ad, prev_aq = sel.copy(), A, ad.copy(), aq.copy()
            held_prev, held_prev_d, held_prev_q = held.copy(), held_d.copy(), held_q.copy()
        A = np.zeros((u, dim))
        ad, aq = np.zeros(u), np.zeros(u)

        for lvl in range(len(tree.levels) - 1, -1, -1):
            pos = tree.levels[lvl]
            ch = tree.children[pos]  # (B, k)
            inner = tree.n_children[pos] > 0
            appr = np.zeros((pos.size, k), dtype=bool)
            if inner.any():
                ip, ich = pos[inner], ch[inner]
                if fresh:
                    appr[inner] = np.arange(k)[None, :] < tree.n_children[ip][:, None]
                else:
                    others = np.broadcast_to(G, (ip.size, dim)).copy()
                    others_d = np.full(ip.size, gd)
                    others_q = np.full(ip.size, gq)
                    for j in range(k):
                        others -= held_prev[ich[:, j]]
                        others_d -= held_prev_d[ich[:, j]]
                        others_q -= held_prev_q[ich[:, j]]
                    obj = score_combinations(
                        model, others, held_prev[ich], new_sub[ich], others_d, others_q,
                        held_prev_d[ich], new_d[ich], held_prev_q[ich], new_q[ich], n[ip], alpha[ip], beta[ip])
                    valid = combo_bits[None, :] < (1 << tree.n_children[ip])[:, None]
                    choice = reservoir_argmin_rows(np.where(valid, obj, np.inf), bank, ip)
                    appr[inner] = ((choice[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)
                    appr[inner] &= np.arange(k)[None, :] < tree.n_children[ip][:, None]
                flat_ch = ich.ravel()
                take = appr[inner].ravel()
                real = flat_ch < u
                sel_ch = flat_ch[real]
                t = take[real]
                held[sel_ch] = np.where(t[:, None], new_sub[sel_ch], held_prev[sel_ch])
                held_d[sel_ch] = np.where(t, new_d[sel_ch], held_prev_d[sel_ch])
                held_q[sel_ch] = np.where(t, new_q[sel_ch], held_prev_q[sel_ch])
                acc = np.zeros((ip.size, dim))
                acc_d, acc_q = np.zeros(ip.size), np.zeros(ip.size)
                for j in range(k):  # the zero row of a missing child adds exactly 0.0
                    acc += held[ich[:, j]]
                    acc_d += held_d[ich[:, j]]
                    acc_q += held_q[ich[:, j]]
                A[ip], ad[ip], aq[ip] = acc, acc_d, acc_q
            approvals[pos] = appr
            for bpos, batch in batches[lvl]:
                _choose_plans(bpos, batch, model, G, gd, gq, prev_sel, prev_A, prev_ad, prev_aq,
                              A, ad, aq, n, alpha, beta, bank, sel, new_sub, new_d, new_q)

        # top-down: which subtrees keep this iteration's selections
        G_new, gd_new, gq_new = new_sub[0].copy(), float(new_d[0]), float(new_q[0])
        final = it + 1 >= config.iterations
        if not final and config.converge_after is not None:
            cost = float(model(G_new))
            unchanged = unchanged + 1 if cost == last_cost else 0
            last_cost = cost
            final = unchanged >= config.converge_after
        kept = np.ones(u, dtype=bool)
        for lvl in range(1, len(tree.levels)):
            pos = tree.levels[lvl]
            par = tree.parent[pos]
            kept[pos] = kept[par] & approvals[par, tree.slot[pos]]
        if not fresh:
            rev = ~kept
            sel[rev] = prev_sel[rev]
            A[rev] = prev_A[rev]
            ad[rev], aq[rev] = prev_ad[rev], prev_aq[rev]
            held[:u][rev] = held_prev[:u][rev]
            held_d[:u][rev], held_q[:u][rev] = held_prev_d[:u][rev], held_prev_q[:u][rev]
        if measure_bytes:
            res.bytes += _count_bytes(order, tree, it, n, new_sub, new_d, new_q, kept, final, G_new, gd_new, gq_new, run)
        res.messages += 2 * (u - 1)
        G, gd, gq = G_new, gd_new, gq_new
        n = np.full(u, n[0])
        res.record(model, G, gd, gq, int(n[0]), [int(s) for s in sel[np.argsort(pidx)]])
        if final:
            break
    res.wall_s = time.perf_counter() - t0
    return res


def _batches(pos: np.ndarray, plans, local, model) -> list[tuple[np.ndarray, PlanBatch]]:
    sets = [plans[p] for p in pos]
    if model.integral and all(s.sparse for s in sets):
        return [(pos, PlanBatch.build(sets, [local[p] for p in pos], model))]
    if model.integral and any(s.sparse for s in sets):
        return [(pos[i : i + 1], PlanBatch.single(s, local[p], model)) for i, (s, p) in enumerate(zip(sets, pos))]
    per = max(len(s) for s in sets) * sets[0].dim
    step = max(1, _DENSE_BATCH_ELEMENTS // per)
    return [(pos[i : i + step], PlanBatch.build(sets[i : i + step], [local[p] for p in pos[i : i + step]], model))
            for i in range(0, pos.size, step)]


def _choose_plans(pos, batch: PlanBatch, model, G, gd, gq, prev_sel, prev_A, prev_ad, prev_aq,
                  A, ad, aq, n, alpha, beta, bank, sel, new_sub, new_d, new_q) -> None:
    """Own plan of every agent in `pos`, then the subtree response each sends up."""
    rows = np.arange(pos.size)
    base = np.broadcast_to(G, (pos.size, G.size)).copy()
    prev = prev_sel[pos]
    batch.add_selected(base, prev, -1.0)
    prev_own = np.where(prev >= 0, batch.local[rows, np.maximum(prev, 0)], 0.0)
    base -= prev_A[pos]
    base += A[pos]
    cur_d = gd - prev_ad[pos] + ad[pos] - prev_own
    cur_q = gq - prev_aq[pos] + aq[pos] - prev_own * prev_own
    obj = score_plans(model, base, batch, cur_d, cur_q, n[pos], alpha[pos], beta[pos])
    chosen = reservoir_argmin_rows(obj, bank, pos)
    sel[pos] = chosen
    sub = A[pos].copy()
    batch.add_selected(sub, chosen)
    own = batch.local[rows, chosen]
    new_sub[pos] = sub
    new_d[pos] = ad[pos] + own
    new_q[pos] = aq[pos] + own * own


def _count_bytes(order, tree, it, n, new_sub, new_d, new_q, kept, final, G, gd, gq, run) -> int:
    """Encoded size of every message the cores would send in this iteration."""
    total = 0
    g_vec = wire.encode_vector(G)
    for p in range(1, tree.size):
        up = Up(run, 0, it, order[p], int(tree.subtree[p]), new_sub[p], float(new_d[p]), float(new_q[p]))
        total += len(wire.encode(up))
        par = int(tree.parent[p])
        down = Down(run, 0, it, order[par], int(n[0]), bool(kept[p]), final, G, gd, gq)
        total += len(wire.encode(down, vector=g_vec))
    return total
