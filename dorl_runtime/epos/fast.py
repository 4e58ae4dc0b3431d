"""The vectorised fast path: the cores' selections, computed level by level without messages.

The tree is walked bottom-up one depth at a time; all agents of a depth decide together in
batched numpy through the same kernels the cores call (`kernels.py`), whose results per agent do
not depend on the batch, and every agent draws ties from its own generator. The top-down phase is
reduced to which subtrees are kept. So for the same problem, config and seed this returns exactly
what `engine.run_cores` returns (a test proves it), at a fraction of the cost.

It counts the 2·(U − 1) messages per iteration the cores would send and, with
`measure_bytes=True`, reports the bytes they would take on the wire: the integer path computes
each message's size from its counts (`wire_size.py`), the generic (reference) path encodes each.
"""

from __future__ import annotations

import time

import numpy as np

from dorl_runtime.epos import wire, wire_size
from dorl_runtime.epos.costs import GlobalCost, local_costs
from dorl_runtime.epos.fast_sparse import SparseRun, reference_mode_fits
from dorl_runtime.epos.kernels import (
    PlanBatch, Responses, StopRule, Weights, accept_children, accepted_children, children_objective,
    plan_objective, reservoir_argmin_rows, subtree_response, valid_combinations,
)
from dorl_runtime.epos.messages import Down, Up
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult
from dorl_runtime.epos.rng import JavaRandomBank, agent_seed
from dorl_runtime.epos.tree import Tree, order_members

_DENSE_BATCH_ELEMENTS = 1 << 22  # cap on B·L·D floats per dense scoring batch
_all = np.logical_and.reduce  # the ufunc itself: ndarray.all goes through a Python-level wrapper first


def run_fast(problem: EposProblem, config: EposConfig, *, measure_bytes: bool = False, run: int = 0) -> EposResult:
    """The cores' result for this problem and config, computed without messages.

    Integer problems (sparse integer plans, integer goal) take the moment-based path of
    `fast_sparse.py`, under either arithmetic (under the reference's it recomputes near ties in
    the reference's order, so it selects what the generic path selects); others the generic
    batched path below.
    """
    model = problem.model(config) if problem.integral else None
    if model is not None and (model.integral or reference_mode_fits(problem, config)):
        sparse = SparseRun(problem, config, model=model)  # checked here: not again
        if measure_bytes:
            d, count = problem.dim, _ByteCount(sparse.order, sparse.tree, run)
            # whole rows (response | zeroed scratch | local sums): compared whole, sized by their first d
            sparse.on_iteration = lambda r, it, G, gd, gq: count(it, int(r.n_sent[0]), r.new[: r.u], r.sel_sent, d)
        return sparse.run()
    return GenericRun(problem, config).run(measure_bytes=measure_bytes, run=run)


class GenericRun:
    """The batched path for any problem: each depth of the tree decides in the shared kernels.

    Arrays are indexed by heap position; `held` and `new` carry an extra zero row (index U)
    standing in for missing children, so gathers over `tree.children` need no masks.
    """

    def __init__(self, problem: EposProblem, config: EposConfig) -> None:
        self.cfg = config
        self.model = problem.model(config)
        self.order = order_members(problem.ids)
        index_of = {aid: i for i, aid in enumerate(problem.ids)}
        self.pidx = np.array([index_of[a] for a in self.order])  # position -> problem index
        self.problem_order = np.argsort(self.pidx)
        self.u, self.dim, self.k = problem.agents, problem.dim, config.children
        self.tree = Tree(self.u, self.k)
        plans = [problem.plans[i] for i in self.pidx]
        local = [local_costs(config.local_cost, ps.costs) for ps in plans]
        alpha, beta = config.weights(self.u)
        self.alpha, self.beta = alpha[self.pidx], beta[self.pidx]
        self.bank = JavaRandomBank([agent_seed(config.seed, a) for a in self.order])
        self.batches = [[(bpos, batch, Weights.of(self.alpha[bpos], self.beta[bpos]))
                         for bpos, batch in _batches(level, plans, local, self.model)] for level in self.tree.levels]
        self.inner = [level[self.tree.n_children[level] > 0] for level in self.tree.levels]  # nodes with children
        self.inner_weights = [Weights.of(self.alpha[ip], self.beta[ip]) for ip in self.inner]
        self.valid = valid_combinations(self.tree.n_children, self.k)

    def run(self, *, measure_bytes: bool, run: int) -> EposResult:
        t0 = time.perf_counter()
        u, dim, tree = self.u, self.dim, self.tree
        sel = np.full(u, -1, dtype=np.int64)
        agg = Responses.zeros(u, dim)  # each node's sum of its children's responses as held (A)
        held = Responses.zeros(u + 1, dim)  # each subtree's response as its parent holds it
        new = Responses.zeros(u + 1, dim)  # each subtree's response as sent this iteration
        n = tree.subtree.astype(np.float64)  # agents as each one knows: its subtree's, until the first top-down
        G = Responses(np.zeros(dim), np.zeros(2))
        approvals = np.ones((u, self.k), dtype=bool)
        stop = StopRule(self.cfg, self.model)
        res = EposResult(engine="fast")
        for it in range(self.cfg.iterations):
            fresh = it == 0
            if fresh:
                prev_sel, prev_agg, held_prev = np.full(u, -1, dtype=np.int64), Responses.zeros(u, dim), held.copy()
            else:
                prev_sel, prev_agg, held_prev = sel.copy(), agg, held.copy()
            agg = Responses.zeros(u, dim)
            for lvl in range(len(tree.levels) - 1, -1, -1):  # bottom-up, one depth at a time
                approvals[tree.levels[lvl]] = self._choose_children(lvl, fresh, G, held_prev, new, held, agg, n)
                for bpos, batch, weights in self.batches[lvl]:
                    obj = plan_objective(self.model, batch, G, prev_sel[bpos], prev_agg.rows(bpos), agg.rows(bpos),
                                         n[bpos], weights)
                    sel[bpos] = reservoir_argmin_rows(obj, self.bank, bpos)
                    new.put(bpos, subtree_response(batch, sel[bpos], agg.rows(bpos)))
            # top-down: the root's response is global; subtrees not approved all the way revert
            G = Responses(new.vec[0].copy(), new.local[0].copy())
            gd, gq = G.local.tolist()
            final = stop.is_final(it, G.vec)
            kept = self._kept(approvals)
            if not fresh:
                rev = np.flatnonzero(~kept)
                sel[rev] = prev_sel[rev]
                agg.put(rev, prev_agg.rows(rev))
                held.put(rev, held_prev.rows(rev))
            if measure_bytes:
                res.bytes += _count_bytes(self.order, tree, it, n, new.vec, new.local[:, 0], new.local[:, 1], kept,
                                          final, G.vec, gd, gq, run)
            res.messages += 2 * (u - 1)
            n = np.full(u, n[0])
            res.record(self.model, G.vec, gd, gq, int(n[0]), [int(s) for s in sel[self.problem_order]])
            if final:
                break
        res.wall_s = time.perf_counter() - t0
        return res

    def _choose_children(self, lvl: int, fresh: bool, G: Responses, held_prev: Responses, new: Responses,
                         held: Responses, agg: Responses, n: np.ndarray) -> np.ndarray:
        """Accept or keep each child's new response at one depth; fills `held` and `agg` for it.

        Returns the depth's approvals, (B, k). A first iteration has no global view to score
        combinations against: every child's response is taken.
        """
        appr = np.zeros((self.tree.levels[lvl].size, self.k), dtype=bool)
        ip = self.inner[lvl]
        if ip.size == 0:
            return appr
        ich = self.tree.children[ip]  # (B, k), U where a child is missing
        has = self.tree.has_child[ip]
        prev, cand = held_prev.rows(ich), new.rows(ich)
        if fresh:
            take = has
        else:
            obj = children_objective(self.model, G, prev, cand, n[ip], self.inner_weights[lvl])
            choice = reservoir_argmin_rows(np.where(self.valid[ip], obj, np.inf), self.bank, ip)
            take = accepted_children(choice, self.k, has)
        kept, total = accept_children(take, prev, cand)
        held.put(ich, kept)  # a missing child writes row U's zeros back onto it
        agg.put(ip, total)
        appr[: ip.size] = take  # heap order: a depth's nodes with children come first
        return appr

    def _kept(self, approvals: np.ndarray) -> np.ndarray:
        """Which subtrees keep this iteration's selections: approved on every edge from the root."""
        tree = self.tree
        kept = np.ones(self.u, dtype=bool)
        for lvl in range(1, len(tree.levels)):
            pos = tree.levels[lvl]
            par = tree.parent[pos]
            kept[pos] = kept[par] & approvals[par, tree.slot[pos]]
        return kept


def _batches(pos: np.ndarray, plans: list[PlanSet], local: list[np.ndarray],
             model: GlobalCost) -> list[tuple[np.ndarray, PlanBatch]]:
    """One depth's agents in scoring batches: all at once when sparse, capped in size when dense."""
    sets = [plans[p] for p in pos]
    if model.integral and all(s.sparse for s in sets):
        return [(pos, PlanBatch.build(sets, [local[p] for p in pos], model))]
    if model.integral and any(s.sparse for s in sets):
        return [(pos[i : i + 1], PlanBatch.single(s, local[p], model)) for i, (s, p) in enumerate(zip(sets, pos))]
    per = max(len(s) for s in sets) * sets[0].dim
    step = max(1, _DENSE_BATCH_ELEMENTS // per)
    return [(pos[i : i + step], PlanBatch.build(sets[i : i + step], [local[p] for p in pos[i : i + step]], model))
            for i in range(0, pos.size, step)]


class _ByteCount:
    """Encoded size of every message the cores would send in an iteration, without encoding.

    `wire_size` gives each message's length from its fields and its vector's counts (proven equal
    to `len(wire.encode(...))` in tests/test_epos_fast.py); the header fields that never change
    in a fault-free run (run, epoch 0, senders, subtree sizes) are summed once.
    """

    def __init__(self, order, tree: Tree, run: int) -> None:
        self.run, self.count = run, tree.size - 1
        self.up_fixed = sum(wire_size.up_size(run, 0, 0, order[p], int(tree.subtree[p]), 0) - 1
                            for p in range(1, tree.size))
        self.down_fixed = sum(wire_size.down_size(run, 0, 0, order[int(tree.parent[p])], 1, 0) - 2
                              for p in range(1, tree.size))
        self.last: np.ndarray | None = None  # last iteration's responses and their sizes: most repeat
        self.sizes = np.zeros(tree.size, dtype=np.int64)
        # heap order puts the nodes with children first: positions n_inner… are the leaves, whose
        # response is their plan alone, so a leaf that kept its plan index sent the same vector
        self.n_inner = int((tree.n_children > 0).sum())
        self.last_sel: np.ndarray | None = None

    def __call__(self, it: int, agents: int, responses: np.ndarray, selected: np.ndarray | None = None,
                 dim: int | None = None) -> int:
        """Bytes of iteration `it`; `responses` (U, D) holds the subtrees' responses by heap
        position as sent up, so row 0, the root's, is the global response sent down;
        `selected`, each position's plan index, lets the leaves be compared by index alone.
        With `dim`, each row's response is its first `dim` columns and the rest are compared with
        it (a row whose extra columns alone changed is sized again, to the same size): whole
        contiguous rows compare several times faster than their [:, :dim] slices."""
        if self.count == 0:
            return 0
        dim = responses.shape[1] if dim is None else dim
        if self.last is None:
            self.last = responses.copy()
            self.sizes[:] = wire_size.vector_sizes(responses[:, :dim])
        else:
            if selected is None or self.last_sel is None:
                changed = (~_all(responses == self.last, axis=1)).nonzero()[0]
            else:  # a leaf whose index changed may still send an equal vector: sized again, the same
                m = self.n_inner
                changed = np.concatenate([(~_all(responses[:m] == self.last[:m], axis=1)).nonzero()[0],
                                          m + (selected[m:] != self.last_sel[m:]).nonzero()[0]])
            if changed.size:
                self.last[changed] = responses[changed]
                self.sizes[changed] = wire_size.vector_sizes(self.last[changed][:, :dim])
        if selected is not None:
            self.last_sel = selected.copy()
        per = wire_size.int_size(it)
        ups = self.up_fixed + self.count * per + int(self.sizes[1:].sum())
        downs = self.down_fixed + self.count * (per + wire_size.int_size(agents) + int(self.sizes[0]))
        return ups + downs


def _count_bytes(order, tree, it, n, new_sub, new_d, new_q, kept, final, G, gd, gq, run) -> int:
    """Encoded size of every message the cores would send in this iteration, by encoding each:
    the reference path's count (`--exact`), which the default's `_ByteCount` is checked against."""
    total = 0
    g_vec = wire.encode_vector(G)
    for p in range(1, tree.size):
        up = Up(run, 0, it, order[p], int(tree.subtree[p]), new_sub[p], float(new_d[p]), float(new_q[p]))
        total += len(wire.encode(up))
        par = int(tree.parent[p])
        down = Down(run, 0, it, order[par], int(n[0]), bool(kept[p]), final, G, gd, gq)
        total += len(wire.encode(down, vector=g_vec))
    return total
