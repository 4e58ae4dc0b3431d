"""A faster PPO update for long recurrent rollouts (MAPPO's minute steps): the `bptt` kernel.

Same networks, same parameters, same function and gradients as the `torch` kernel (nn.GRU +
autograd), up to float rounding; three things make it cheaper on a CPU:

* **Hand-written backpropagation through time** (`gru_layer`): the forward pass is ATen's CPU
  GRU cell step for step (bit for bit the same hidden states as nn.GRU, tested); the backward pass
  keeps one (n × 3H)·(3H × H) product per step (ATen's fused tanh/sigmoid derivative kernels for
  the gates) and computes the weight gradient of all steps as one matrix product, instead of
  autograd's graph of ~20 small nodes per step.
* **Packed chunks**: rows are sorted by their length (the chunk's last real step + 1), so the
  steps after a chunk's last real step — MAPPO's no-op padding at a period's end — are not
  computed at all. Nothing before them depends on them (the GRU is causal), so this is exact.
* **Segmented input projection**: the first `static` observation columns are constant within a
  segment of consecutive steps (MAPPO: DO-RL's 199-value period observation, constant over the
  30 minutes of a period). The layer norm + first projection W·LN(x) is linear in x once the
  norm's mean and scale are known, W·LN(x) = rstd·(W_γ·x − μ·W_γ·1) + W·β, so W_γ·x splits into a
  per-segment product (done once per segment instead of once per step) and a small per-step one
  over the remaining columns; μ and rstd depend only on the data and are computed once per
  update. The critic's joint projection over all U observations (4 240 columns on the basic map)
  splits the same way. When every packed row keeps one segment over the steps it runs (chunks
  inside a period: MAPPO's 10-minute chunks of 30-minute periods), the static part is one
  (rows × out) product broadcast over the chunk's steps (`_ColumnStaticNorm`), which writes the
  (steps × rows × out) result once instead of gathering, copying and scaling it.

The rollout records the actor's hidden states and log π_old from the numpy policy that acted
(`rollout.collect(torch_actor=False)`), and the critic is evaluated once per rollout over whole
episodes (`critic_values`) instead of once per step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dorl_runtime.coordinator.critic import CentralCritic
from dorl_runtime.coordinator.policy import RecurrentActor


# -- one GRU layer with a hand-written backward ------------------------------------------------

# ATen's fused derivative kernels (grad·(1 − y²), grad·y·(1 − y)): one pass each instead of two or three
_tanh_backward = torch.ops.aten.tanh_backward.grad_input
_sigmoid_backward = torch.ops.aten.sigmoid_backward.grad_input


class _GRULayer(torch.autograd.Function):
    """gi (L, N, 3H) input gates (W_ih·x + b_ih, precomputed), h0 (N, H) → y (L, N, H).

    counts[t] = rows still running at step t, non-increasing, counts[0] = N: rows are sorted by
    length and row i runs steps 0..len_i − 1; y is 0 where a row has stopped."""

    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh, counts):
        L, N, G = gi.shape
        H = G // 3
        y = gi.new_empty(L, N, H)
        rz_all = gi.new_empty(L, N, 2 * H)  # r, z after the sigmoid
        n_all = gi.new_empty(L, N, H)  # the candidate n after the tanh
        hn_all = gi.new_empty(L, N, H)  # W_hn·h + b_hn, the part r multiplies
        wt = w_hh.t()
        h = h0
        for t in range(L):
            n = counts[t]
            g, rz, nt, ht = gi[t, :n], rz_all[t, :n], n_all[t, :n], y[t, :n]
            gh = torch.addmm(b_hh, h[:n], wt)
            # ATen's GRU cell, op for op (the same bits as nn.GRU on the CPU)
            torch.add(gh[:, : 2 * H], g[:, : 2 * H], out=rz).sigmoid_()
            hn = hn_all[t, :n].copy_(gh[:, 2 * H :])
            torch.mul(hn, rz[:, :H], out=nt).add_(g[:, 2 * H :]).tanh_()
            torch.sub(h[:n], nt, out=ht).mul_(rz[:, H:]).add_(nt)
            if n < N:
                y[t, n:] = 0.0
            h = ht
        ctx.save_for_backward(h0, w_hh, y, rz_all, n_all, hn_all)
        ctx.counts = counts
        return y

    @staticmethod
    def backward(ctx, dy):
        h0, w_hh, y, rz_all, n_all, hn_all = ctx.saved_tensors
        counts = ctx.counts
        L, N, H = y.shape
        dgi = dy.new_empty(L, N, 3 * H)  # d a_r, d a_z, d a_n: also d(W_hh·h + b_hh) but for its n part,
        dghn = dy.new_empty(L, N, H)  # which is d a_n·r
        dy = dy.contiguous()
        w_rz, w_n = w_hh[: 2 * H], w_hh[2 * H :]
        need_h0 = ctx.needs_input_grad[1]
        tmp = dy.new_empty(N, H)
        bufs = (dy.new_empty(N, H), dy.new_empty(N, H))  # d h_(t−1), alternately
        dh = dy[L - 1]  # d h_t: the output's gradient and what flows back from step t + 1
        for t in range(L - 1, -1, -1):
            n = counts[t]
            hp = (h0 if t == 0 else y[t - 1])[:n]
            rz, nt, hn = rz_all[t, :n], n_all[t, :n], hn_all[t, :n]
            r, z = rz[:, :H], rz[:, H:]
            d, g = dh[:n], dgi[t, :n]
            # h = n + z·(h_prev − n), n = tanh(a_n), a_n = g_n + r·hn, r, z = σ(a_r), σ(a_z)
            q = torch.addcmul(d, d, z, value=-1.0, out=tmp[:n])  # d n = dh·(1 − z)
            d_n = _tanh_backward(q, nt, grad_input=g[:, 2 * H :])  # d a_n = d n·(1 − n²)
            q = torch.sub(hp, nt, out=tmp[:n]).mul_(d)  # d z = dh·(h_prev − n)
            _sigmoid_backward(q, z, grad_input=g[:, H : 2 * H])  # d a_z = d z·z·(1 − z)
            q = torch.mul(d_n, hn, out=tmp[:n])  # d r = d a_n·hn
            _sigmoid_backward(q, r, grad_input=g[:, :H])  # d a_r = d r·r·(1 − r)
            d_hn = torch.mul(d_n, r, out=dghn[t, :n])
            if n < N:
                dgi[t, n:] = 0.0
                dghn[t, n:] = 0.0
            if t > 0 or need_h0:
                # d h_(t−1) = dy_(t−1) + dh·z + d a_rz·W_rz + d hn·W_n (a stopped row: dy_(t−1) alone)
                nxt = bufs[t % 2]
                if t > 0:
                    torch.addcmul(dy[t - 1, :n], d, z, out=nxt[:n])
                    nxt[n:] = dy[t - 1, n:]
                else:
                    torch.mul(d, z, out=nxt[:n])
                    nxt[n:] = 0.0
                nxt[:n].addmm_(g[:, : 2 * H], w_rz).addmm_(d_hn, w_n)
                dh = nxt
        # the weight gradient of all steps at once: dWᵀ = Σ_t h_(t−1)ᵀ·dgh_t (this orientation, and
        # the bias gradient as a product with ones, run faster than dgh_tᵀ·h_(t−1) and a column sum)
        g_rz = dgi.reshape(L * N, 3 * H)[:, : 2 * H]
        g_n = dghn.reshape(L * N, H)
        dw_rz, dw_n = h0.t().mm(g_rz[:N]), h0.t().mm(g_n[:N])
        if L > 1:
            hp_all = y[:-1].reshape((L - 1) * N, H)
            dw_rz.addmm_(hp_all.t(), g_rz[N:])
            dw_n.addmm_(hp_all.t(), g_n[N:])
        ones = dy.new_ones(L * N)
        db = torch.cat([torch.mv(g_rz.t(), ones), torch.mv(g_n.t(), ones)])
        return dgi, (dh if need_h0 else None), torch.cat([dw_rz, dw_n], 1).t(), db, None


def gru_layer(gi: torch.Tensor, h0: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor,
              counts: Sequence[int] | None = None) -> torch.Tensor:
    """One GRU layer over precomputed input gates; `counts` as in `_GRULayer` (None: all rows
    run all steps)."""
    L, N, _ = gi.shape
    c = tuple(int(x) for x in counts) if counts is not None else (N,) * L
    if len(c) != L or c[0] != N or any(a < b for a, b in zip(c, c[1:])):
        raise ValueError(f"counts must be non-increasing from N = {N} over {L} steps, got {c}")
    return _GRULayer.apply(gi, h0, w_hh, b_hh, c)


class _Linear(torch.autograd.Function):
    """x·Wᵀ + b for a tall x (rows × in), as torch's addmm, with a backward that computes the
    weight gradient as (xᵀ·dy)ᵀ and the bias gradient as dyᵀ·1: for MAPPO's 30 720 × 64 inputs
    these run faster than autograd's dyᵀ·x and column sum."""

    @staticmethod
    def forward(ctx, x, w, b):
        ctx.save_for_backward(x, w)
        return torch.addmm(b, x, w.t())

    @staticmethod
    def backward(ctx, dy):
        x, w = ctx.saved_tensors
        dx = dy.mm(w) if ctx.needs_input_grad[0] else None
        return dx, x.t().mm(dy).t(), torch.mv(dy.t(), dy.new_ones(len(dy)))


def linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x·Wᵀ + b of (rows, in) inputs: torch.addmm's values, a faster backward (`_Linear`)."""
    return _Linear.apply(x, w, b)


def gru_stack(gru: nn.GRU, gi0: torch.Tensor, h0: torch.Tensor, counts: Sequence[int] | None = None) -> list[torch.Tensor]:
    """The layers of `gru` from the first layer's input gates gi0 (L, N, 3H) and h0 (layers, N,
    H); every layer's outputs (L, N, H), the last one first-class (what the head reads)."""
    L, N, _ = gi0.shape
    H = gru.hidden_size
    ys = [gru_layer(gi0, h0[0], gru.weight_hh_l0, gru.bias_hh_l0, counts)]
    for k in range(1, gru.num_layers):
        w_ih, b_ih = getattr(gru, f"weight_ih_l{k}"), getattr(gru, f"bias_ih_l{k}")
        gi = linear(ys[-1].reshape(L * N, H), w_ih, b_ih).reshape(L, N, 3 * H)
        ys.append(gru_layer(gi, h0[k], getattr(gru, f"weight_hh_l{k}"), getattr(gru, f"bias_hh_l{k}"), counts))
    return ys


# -- the rollout's observations, split into segments ---------------------------------------------


@dataclass
class SegmentedObs:
    """A rollout's observations (T, E, U, D) as per-segment static parts + per-step dynamic parts,
    with the layer-norm statistics each network input needs (computed once per rollout).

    `dyn` ends with −μ (the norm's mean, negated), so that one matrix product gives
    W_γ·x_dyn − μ·W_γ·1 (`_segmented_linear`)."""

    seg: torch.Tensor  # (T, E, U) int64: segment of each agent step
    static: torch.Tensor  # (n_seg, Ds) the static columns of each segment
    dyn: torch.Tensor  # (T, E, U, Dd' + 1): dynamic columns (+ one-hot agent ids when used), −μ
    rstd: torch.Tensor  # (T, E, U) 1 / sqrt(var + eps) of the agent's input (obs + ids)
    jseg: torch.Tensor  # (T, E) joint segment of each swarm step
    jstatic: torch.Tensor  # (n_jseg, U·Ds)
    jdyn: torch.Tensor  # (T, E, U·Dd + 1) dynamic columns of the joint observation (no ids), −μ
    jrstd: torch.Tensor  # (T, E)

    @classmethod
    def build(cls, obs: np.ndarray, static_dims: int, n_ids: int, eps: float,
              mask: np.ndarray | None = None, dones: np.ndarray | None = None) -> "SegmentedObs":
        """`mask` (T, E, U) marks the steps that count (0: a padded step) and `dones` (T, E) the
        episode ends; padded steps then take their static columns from a counted step
        (`_padded_static_sources`), so they open no segment of their own."""
        T, E, U, D = obs.shape
        Ds = int(static_dims)
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        st = x[..., :Ds]
        if mask is not None and Ds:
            src = torch.from_numpy(_padded_static_sources(mask, dones))
            st = torch.gather(st, 0, src[..., None].expand(T, E, U, Ds))
        new = torch.ones((T, E, U), dtype=torch.bool)
        if Ds:
            new[1:] = (st[1:] != st[:-1]).any(-1)
        # segment ids in (E, U, T) order, so one agent's segments are consecutive
        order = new.permute(1, 2, 0)
        ids = (torch.cumsum(order.reshape(-1), 0) - 1).reshape(E, U, T).permute(2, 0, 1)
        static = st.permute(1, 2, 0, 3)[order]
        jnew = new.any(-1)
        jorder = jnew.t()
        jids = (torch.cumsum(jorder.reshape(-1), 0) - 1).reshape(E, T).t()
        jstatic = st.permute(1, 0, 2, 3)[jorder].reshape(int(jorder.sum()), U * Ds)
        dyn = x[..., Ds:]
        # layer-norm statistics from per-segment and per-step sums, in float64
        s64, d64 = static.double(), dyn.double()
        seg_sum, seg_sq = s64.sum(-1), (s64 * s64).sum(-1)
        row_sum = seg_sum[ids] + d64.sum(-1)  # (T, E, U) over the D observation columns
        row_sq = seg_sq[ids] + (d64 * d64).sum(-1)
        jmu = row_sum.sum(-1) / (U * D)
        jvar = (row_sq.sum(-1) / (U * D) - jmu * jmu).clamp(min=0.0)
        if n_ids:  # the one-hot id adds a 1 to the sum and to the sum of squares
            ids_1h = torch.eye(n_ids)[:U].expand(T, E, U, n_ids)
            dyn = torch.cat([dyn, ids_1h], -1)
        mu = (row_sum + (1.0 if n_ids else 0.0)) / (D + n_ids)
        var = ((row_sq + (1.0 if n_ids else 0.0)) / (D + n_ids) - mu * mu).clamp(min=0.0)
        return cls(
            seg=ids.contiguous(), static=static.contiguous(),
            dyn=torch.cat([dyn, -mu.float()[..., None]], -1), rstd=torch.rsqrt(var + eps).float(),
            jseg=jids.contiguous(), jstatic=jstatic.contiguous(),
            jdyn=torch.cat([x[..., Ds:].reshape(T, E, -1), -jmu.float()[..., None]], -1),
            jrstd=torch.rsqrt(jvar + eps).float(),
        )


def _padded_static_sources(mask: np.ndarray, dones: np.ndarray | None) -> np.ndarray:
    """(T, E, U) int64: the step whose static columns each step uses. A run of padded steps
    takes them from the counted step after it, or, when the run ends its episode, from the one
    before it — which is what the padded steps of a real rollout already hold (a period that ends
    early shows the next period's observation, the last one keeps its own). Padded steps count
    for nothing, but which segments exist sets the shapes of the products, and BLAS rounding
    depends on shapes: without this a padded step's content could move a counted gradient in
    its last bits."""
    padded = np.asarray(mask) == 0
    T = padded.shape[0]
    ends = np.zeros(padded.shape[:2], dtype=bool) if dones is None else np.asarray(dones, dtype=bool).copy()
    ends[-1] = True
    src = np.broadcast_to(np.arange(T)[:, None, None], padded.shape).copy()
    reaches_end = np.zeros_like(padded)
    reaches_end[-1] = padded[-1]
    for t in range(T - 2, -1, -1):
        reaches_end[t] = padded[t] & (ends[t][:, None] | reaches_end[t + 1])
    for t in range(1, T):
        src[t] = np.where(reaches_end[t], src[t - 1], src[t])
    for t in range(T - 2, -1, -1):
        src[t] = np.where(padded[t] & ~reaches_end[t], src[t + 1], src[t])
    return src


@dataclass
class Rows:
    """The inputs of some rows (agent steps or swarm steps) of a `SegmentedObs`, gathered once
    and shared by the networks that read them."""

    shape: tuple[int, ...]
    static: torch.Tensor  # (n_used, Ds) the static parts of the segments these rows use
    inv: torch.Tensor  # (rows,) index into `static` of each row
    dyn: torch.Tensor  # (rows, Dd' + 1) dynamic columns and −μ
    rstd: torch.Tensor  # (*shape,)
    # (N,) for (L, N) packed rows whose every column keeps one segment over the steps it runs (a
    # chunk inside one period, MAPPO's case): each column's index into `static`, else None. The
    # projections then give the steps past a column's count (which no GRU reads) that segment too.
    col_inv: torch.Tensor | None = None


def _rows(seg, static, dyn, rstd, idx, counts=None) -> Rows:
    s = seg[idx]
    used, inv = torch.unique(s, return_inverse=True)
    d = dyn[idx]
    col_inv = None
    if counts is not None:
        L, N = inv.shape
        running = torch.arange(N)[None, :] < torch.as_tensor(list(counts))[:, None]
        if bool(((inv == inv[:1]) | ~running).all()):
            col_inv = inv[0].contiguous()
    return Rows(tuple(s.shape), static[used], inv.reshape(-1), d.reshape(-1, d.shape[-1]), rstd[idx], col_inv)


class _ColumnStaticNorm(torch.autograd.Function):
    """rstd·(S[n] + x·W_dynᵀ) + shift over (L, N) steps whose static part S (N, out) is the same
    for all L steps of column n — `_segmented_linear` with a layer norm, computed as
    (rstd·S + shift) + (rstd·x)·W_dynᵀ: one pass over the (L, N, out) output besides the product
    (instead of a gather, a copy and a scaling pass), and a backward that reduces the output's
    gradient over the L steps once per column instead of scattering it row by row."""

    @staticmethod
    def forward(ctx, S, w_dyn, shift, dyn, rstd):
        L, N = rstd.shape
        xs = dyn * rstd.reshape(L * N, 1)  # the dynamic columns (and −μ), scaled
        out = torch.addcmul(shift, rstd[..., None], S[None], out=S.new_empty(L, N, S.shape[1]))
        out.view(L * N, -1).addmm_(xs, w_dyn.t())
        ctx.save_for_backward(xs, rstd)
        return out

    @staticmethod
    def backward(ctx, dout):
        xs, rstd = ctx.saved_tensors
        L, N = rstd.shape
        dout = dout.contiguous()
        d2 = dout.view(L * N, -1)
        dS = dout[0] * rstd[0, :, None]
        for t in range(1, L):
            dS.addcmul_(dout[t], rstd[t, :, None])
        return dS, xs.t().mm(d2).t(), torch.mv(d2.t(), d2.new_ones(L * N)), None, None


def agent_rows(so: SegmentedObs, times, envs, agents, counts: Sequence[int] | None = None) -> Rows:
    """The agent steps (time, env, agent), index tensors of one shape; `counts`, for (L, N) packed
    rows, as in `gru_layer` (the rows running at each step: only their steps need be exact)."""
    return _rows(so.seg, so.static, so.dyn, so.rstd, (times, envs, agents), counts)


def swarm_rows(so: SegmentedObs, times, envs) -> Rows:
    """The swarm steps (time, env): the joint observations."""
    return _rows(so.jseg, so.jstatic, so.jdyn, so.jrstd, (times, envs))


def _segmented_linear(weight, bias, norm, Ds, rows: Rows):
    """W·LN(x) + b (W·x + b without a norm) of `rows`: (*rows.shape, out).

    With W_γ = W·diag(γ): W·LN(x) = rstd·(W_γ·x − μ·W_γ·1) + W·β, and W_γ·x = W_γ,static·x_static
    (one product per segment) + W_γ,dyn·x_dyn; the −μ column of rows.dyn meets the W_γ·1 column."""
    out_dim = weight.shape[0]
    if norm is not None:
        wg = weight * norm.weight
        shift = torch.mv(weight, norm.bias)
        if bias is not None:
            shift = shift + bias
        w_dyn = torch.cat([wg[:, Ds:], wg.sum(1, keepdim=True)], 1)
    else:
        wg, shift = weight, bias
        w_dyn = torch.cat([wg[:, Ds:], torch.zeros_like(wg[:, :1])], 1)
    if Ds and norm is not None and rows.col_inv is not None:
        S = torch.index_select(rows.static @ wg[:, :Ds].t(), 0, rows.col_inv)
        return _ColumnStaticNorm.apply(S, w_dyn, shift, rows.dyn, rows.rstd)
    if Ds:
        base = torch.index_select(rows.static @ wg[:, :Ds].t(), 0, rows.inv)
        raw = torch.addmm(base, rows.dyn, w_dyn.t())
    else:
        raw = rows.dyn @ w_dyn.t()
    raw = raw.reshape(*rows.shape, out_dim)
    if norm is not None:
        return torch.addcmul(shift, rows.rstd[..., None], raw)
    return raw if shift is None else raw + shift


def actor_gates(actor: RecurrentActor, rows: Rows, Ds: int) -> torch.Tensor:
    """The actor's first-layer input gates W_ih·LN(x) + b_ih of agent `rows`: (*shape, 3H)."""
    g = actor.gru
    return _segmented_linear(g.weight_ih_l0, g.bias_ih_l0, actor.norm, Ds, rows)


def critic_inputs(critic: CentralCritic, rows: Rows, jrows: Rows, col: torch.Tensor, Ds: int) -> torch.Tensor:
    """tanh(W_own·LN(o_u) + W_joint·LN([o_1 … o_U])) — what CentralCritic.forward feeds its GRU —
    for agent `rows` (L, N); the joint part is computed once per swarm step of `jrows` (L, B),
    and row i belongs to swarm-step column col[i]. (L, N, H)."""
    own = _segmented_linear(critic.own.weight, critic.own.bias, critic.own_norm, Ds, rows)
    U, D = critic.n_agents, critic.obs_dim
    H = critic.joint.weight.shape[0]
    w = critic.joint.weight.reshape(H, U, D)
    # the joint projection with its columns regrouped as [all static parts | all dynamic parts]
    wj = torch.cat([w[:, :, :Ds].reshape(H, U * Ds), w[:, :, Ds:].reshape(H, U * (D - Ds))], 1)
    jn = critic.joint_norm
    if jn is not None:
        gamma, beta = jn.weight.reshape(U, D), jn.bias.reshape(U, D)
        jn = _Affine(torch.cat([gamma[:, :Ds].reshape(-1), gamma[:, Ds:].reshape(-1)]),
                     torch.cat([beta[:, :Ds].reshape(-1), beta[:, Ds:].reshape(-1)]))
    joint = _segmented_linear(wj, None, jn, U * Ds, jrows)
    return torch.tanh(own + torch.index_select(joint, 1, col))


@dataclass
class _Affine:
    weight: torch.Tensor
    bias: torch.Tensor


# -- the critic over whole rollouts ---------------------------------------------------------------


@torch.no_grad()
def critic_values(critic: CentralCritic, so: SegmentedObs, Ds: int, chunk_length: int) -> tuple[np.ndarray, np.ndarray]:
    """The critic over whole episodes from a zero state: values (T, E, U), and the hidden states
    (T, layers, E·U, H) before each chunk start t = 0, L, 2L, … (the rest left 0: training reads
    only those) — what the rollout would have recorded stepping the critic itself. nn.GRU runs
    chunk by chunk (its loop is C++; no per-step Python)."""
    T, E, U = so.seg.shape
    col = torch.arange(E).repeat_interleave(U)
    times = torch.arange(T)[:, None].expand(T, E * U)
    agents = torch.arange(U).repeat(E)[None].expand(T, E * U)
    x = critic_inputs(critic, agent_rows(so, times, col[None].expand(T, E * U), agents),
                      swarm_rows(so, times[:, ::U], torch.arange(E)[None].expand(T, E)), col, Ds)
    h = critic.initial_state(E * U)
    states = torch.zeros(T, critic.layers, E * U, critic.hidden)
    ys = []
    for s0 in range(0, T, max(1, min(chunk_length, T))):
        states[s0] = h
        y, h = critic.gru(x[s0 : s0 + chunk_length], h)
        ys.append(y)
    values = critic.head(torch.cat(ys)).reshape(T, E, U)
    return values.numpy(), states.numpy()
