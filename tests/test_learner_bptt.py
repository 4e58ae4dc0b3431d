"""The bptt kernel (coordinator/bptt.py) against nn.GRU, the networks' own forward passes and the
torch kernel: same function, same gradients, same update, up to float rounding."""

import numpy as np
import pytest
import torch

from dorl_runtime.coordinator import bptt
from dorl_runtime.coordinator.critic import CentralCritic
from dorl_runtime.coordinator.learner import PPOLearner
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.policy import NORM_EPS, RecurrentActor
from dorl_runtime.coordinator.rollout import Rollout


def test_gru_stack_is_nn_gru_bit_for_bit():
    # bit for bit at the shipped width (64: whole SIMD vectors); within rounding at any width
    for hidden in (64, 5):
        torch.manual_seed(0)
        gru = torch.nn.GRU(7, hidden, 2)
        x, h0 = torch.randn(6, 4, 7), torch.randn(2, 4, hidden)
        ref, _ = gru(x, h0)
        gi = torch.addmm(gru.bias_ih_l0, x.reshape(-1, 7), gru.weight_ih_l0.t()).reshape(6, 4, 3 * hidden)
        got = bptt.gru_stack(gru, gi, h0)[-1]
        if hidden == 64:
            assert torch.equal(got, ref)
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)


def test_gru_layer_gradients_pass_gradcheck_with_packed_rows():
    torch.manual_seed(1)
    L, N, H = 5, 4, 3
    gi = torch.randn(L, N, 3 * H, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(N, H, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3 * H, H, dtype=torch.float64, requires_grad=True)
    b = torch.randn(3 * H, dtype=torch.float64, requires_grad=True)
    for counts in [None, (4, 4, 3, 1, 1)]:
        assert torch.autograd.gradcheck(lambda *a: bptt.gru_layer(*a, counts), (gi, h0, w, b))


def test_packed_rows_equal_the_full_gru_on_their_real_steps():
    # a row that stops at step k gives the full GRU's outputs and gradients on steps < k
    torch.manual_seed(2)
    gru = torch.nn.GRU(3, 4, 2).double()
    lengths = [6, 4, 4, 1]
    x = torch.randn(6, 4, 3, dtype=torch.float64)
    h0 = torch.randn(2, 4, 4, dtype=torch.float64)
    w = torch.randn(6, 4, 4, dtype=torch.float64)
    mask = torch.tensor([[1.0 if t < n else 0.0 for n in lengths] for t in range(6)], dtype=torch.float64)

    def loss(packed):
        gru.zero_grad()
        if packed:
            gi = torch.addmm(gru.bias_ih_l0, x.reshape(-1, 3), gru.weight_ih_l0.t()).reshape(6, 4, 12)
            y = bptt.gru_stack(gru, gi, h0, [sum(n > t for n in lengths) for t in range(6)])[-1]
        else:
            y, _ = gru(x, h0)
        (y * w * mask[..., None]).sum().backward()
        return y * mask[..., None], {k: p.grad.clone() for k, p in gru.named_parameters()}

    (y1, g1), (y2, g2) = loss(True), loss(False)
    torch.testing.assert_close(y1, y2)
    for k in g1:
        torch.testing.assert_close(g1[k], g2[k], msg=k)


@pytest.mark.parametrize("feature_norm", [True, False])
@pytest.mark.parametrize("agent_ids", [0, 3])
def test_segmented_inputs_equal_the_networks_own_projections(feature_norm, agent_ids):
    torch.manual_seed(3)
    T, E, U, Ds, Dd = 7, 2, 3, 5, 4
    D = Ds + Dd
    rng = np.random.default_rng(0)
    static = rng.normal(size=(3, E, U, Ds)).astype(np.float32)
    obs = np.concatenate([static[[0, 0, 0, 1, 1, 2, 2]], rng.normal(size=(T, E, U, Dd)).astype(np.float32)], -1)
    actor = RecurrentActor(D, 9, 6, 2, feature_norm, agent_ids)
    critic = CentralCritic(D, U, 6, 2, feature_norm, agent_ids)
    for p in list(actor.parameters()) + list(critic.parameters()):  # non-trivial norm weights and biases
        p.data += 0.1 * torch.randn_like(p)
    so = bptt.SegmentedObs.build(obs, Ds, agent_ids, NORM_EPS)
    assert so.static.shape[0] == 3 * E * U and so.jstatic.shape == (3 * E, U * Ds)
    tt = torch.arange(T)[:, None].expand(T, E * U)
    col = torch.arange(E).repeat_interleave(U)
    ee, uu = col[None].expand(T, E * U), torch.arange(U).repeat(E)[None].expand(T, E * U)
    x = torch.from_numpy(obs)
    # actor: W_ih·LN(x) + b_ih
    xa = x if not agent_ids else torch.cat([x, torch.eye(agent_ids)[:U].expand(T, E, U, agent_ids)], -1)
    if feature_norm:
        xa = actor.norm(xa)
    ref = (xa @ actor.gru.weight_ih_l0.t() + actor.gru.bias_ih_l0).reshape(T, E * U, -1)
    torch.testing.assert_close(bptt.actor_gates(actor, bptt.agent_rows(so, tt, ee, uu), Ds), ref, rtol=1e-5, atol=1e-5)
    # critic: what its forward feeds the GRU
    own = x if not agent_ids else torch.cat([x, torch.eye(agent_ids)[:U].expand(T, E, U, agent_ids)], -1)
    joint = x.reshape(T, E, U * D)
    if feature_norm:
        own, joint = critic.own_norm(own), critic.joint_norm(joint)
    want = torch.tanh(critic.own(own) + critic.joint(joint)[:, :, None, :]).reshape(T, E * U, -1)
    got = bptt.critic_inputs(critic, bptt.agent_rows(so, tt, ee, uu), bptt.swarm_rows(so, tt[:, ::U], torch.arange(E)[None].expand(T, E)),
                             col, Ds)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # the critic over whole episodes = the critic stepped one step at a time, as a rollout does
    values, before = bptt.critic_values(critic, so, Ds, chunk_length=3)
    h = critic.initial_state(E * U)
    for t in range(T):
        if t % 3 == 0:  # the states at the chunk starts (all that training reads)
            np.testing.assert_allclose(before[t], h.detach().numpy(), rtol=1e-5, atol=1e-6)
        v, h = critic(x[t : t + 1], h)
        np.testing.assert_allclose(values[t], v[0].detach().numpy(), rtol=1e-5, atol=1e-6)


def toy_rollout(T=23, E=3, U=2, Ds=4, Dd=3, seed=0, padded=True):
    """A rollout with MAPPO's structure: periods of 8 steps whose last steps are padded."""
    rng = np.random.default_rng(seed)
    period = np.arange(T) // 8
    static = rng.normal(size=(T // 8 + 1, E, U, Ds))[period]
    obs = np.concatenate([static, rng.normal(size=(T, E, U, Dd))], -1).astype(np.float32)
    mask = np.ones((T, E, U), dtype=np.float32)
    if padded:
        for e in range(E):
            for p in range(T // 8 + 1):
                k = int(rng.integers(0, 4))
                mask[max(p * 8, min(T, (p + 1) * 8) - k) : min(T, (p + 1) * 8), e] = 0.0
    rewards = rng.normal(size=(T, E, U)) * mask
    H = 6
    return Rollout(
        obs=obs, actions=rng.integers(0, 9, (T, E, U)), logp=np.log(rng.uniform(0.05, 0.2, (T, E, U))).astype(np.float32),
        values=rng.normal(size=(T, E, U)).astype(np.float32), rewards=rewards,
        dones=np.broadcast_to(np.arange(T)[:, None] == T - 1, (T, E)).copy(),
        actor_h=(0.1 * rng.normal(size=(T, 2, E * U, H))).astype(np.float32),
        critic_h=(0.1 * rng.normal(size=(T, 2, E * U, H))).astype(np.float32),
        mask=mask if padded else None,
    )


def update(ro, kernel, static_dims=4, **kw):
    T, E, U, D = ro.obs.shape
    cfg = LearnerConfig(hidden=6, minibatch=20, chunk_length=4, epochs=2, seed=3, recurrent_kernel=kernel, **kw)
    learner = PPOLearner(cfg, D, U, 9, obs_static_dims=static_dims)
    return learner.update(ro, np.random.default_rng(0)), learner.state_dict()


def assert_same_state(a, b):
    for net in ("actor", "critic", "actor_opt", "critic_opt"):
        flat_a, flat_b = _tensors(a[net]), _tensors(b[net])
        assert flat_a.keys() == flat_b.keys()
        for k in flat_a:
            assert torch.equal(flat_a[k], flat_b[k]), f"{net}.{k}"
    assert a["value_norm"] == b["value_norm"]


def _tensors(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _tensors(v, f"{prefix}{k}.")
        elif isinstance(v, torch.Tensor):
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.parametrize("padded, static_dims", [(True, 4), (False, 4), (True, 0)])
def test_the_bptt_update_equals_the_torch_update(padded, static_dims):
    ro = toy_rollout(padded=padded)
    states = {kernel: update(ro, kernel, static_dims) for kernel in ("torch", "bptt")}
    (s1, a), (s2, b) = states["torch"], states["bptt"]
    for k in s1:
        assert s2[k] == pytest.approx(s1[k], rel=1e-4, abs=1e-6), k
    for net in ("actor", "critic"):
        for k in a[net]:
            torch.testing.assert_close(b[net][k], a[net][k], rtol=1e-4, atol=1e-5, msg=f"{net}.{k}")
    assert a["value_norm"] == pytest.approx(b["value_norm"])


@pytest.mark.parametrize("kernel", ["torch", "bptt"])
def test_padded_steps_have_no_influence_on_the_update(kernel):
    # GIVEN a rollout whose padded steps (a suffix of each period, as MAPPO's) are then scrambled
    ro = toy_rollout()
    pad = ro.mask == 0
    assert pad.any() and not pad.all()
    rng = np.random.default_rng(9)
    scrambled = Rollout(**{k: getattr(ro, k).copy() for k in ("obs", "actions", "logp", "values", "rewards", "dones",
                                                                "actor_h", "critic_h", "mask")})
    scrambled.obs[pad] = rng.normal(size=scrambled.obs[pad].shape)
    scrambled.actions[pad] = rng.integers(0, 9, pad.sum())
    scrambled.logp[pad] = rng.normal(size=pad.sum())
    scrambled.values[pad] = rng.normal(size=pad.sum()) * 100
    # THEN the update (networks, optimiser states, value normaliser, logged losses) is the same, bit for bit
    (s1, a), (s2, b) = update(ro, kernel), update(scrambled, kernel)
    assert_same_state(a, b)
    assert losses(s1) == losses(s2)


def test_one_or_two_update_threads_give_the_same_bits():
    ro = toy_rollout()
    (s1, a), (s2, b) = update(ro, "bptt", update_threads=1), update(ro, "bptt", update_threads=2)
    assert_same_state(a, b)
    assert losses(s1) == losses(s2)


def losses(stats):
    return {k: v for k, v in stats.items() if not k.endswith("_s")}  # without the timings


@pytest.mark.parametrize("agent_ids", [0, 3])
def test_the_column_static_projection_equals_the_general_one_on_the_steps_that_run(agent_ids):
    # GIVEN packed rows (L, N) whose columns keep one segment over the steps they run — as chunks
    # inside a period — but not after them (a padded step there shows the next period)
    torch.manual_seed(4)
    T, E, U, Ds, Dd = 8, 2, 3, 5, 4
    rng = np.random.default_rng(1)
    static = rng.normal(size=(2, E, U, Ds)).astype(np.float32)
    obs = np.concatenate([static[[0, 0, 0, 0, 0, 1, 1, 1]], rng.normal(size=(T, E, U, Dd)).astype(np.float32)], -1)
    so = bptt.SegmentedObs.build(obs, Ds, agent_ids, NORM_EPS)
    actor = RecurrentActor(Ds + Dd, 9, 6, 2, True, agent_ids)
    critic = CentralCritic(Ds + Dd, U, 6, 2, True, agent_ids)
    for p in list(actor.parameters()) + list(critic.parameters()):
        p.data += 0.1 * torch.randn_like(p)
    L, N = 4, E * U
    times = (torch.arange(L) + 2)[:, None].expand(L, N)  # steps 2..5: step 5 is the next period's
    envs, agents = torch.arange(E).repeat_interleave(U)[None].expand(L, N), torch.arange(U).repeat(E)[None].expand(L, N)
    counts = [N, N, N, 2]  # the first two columns run into step 5: give them the chunk's own segment
    times = times.clone()
    times[3, :2] = 4
    col = torch.arange(E).repeat_interleave(U)
    swarm = bptt.swarm_rows(so, times[:, ::U], torch.arange(E)[None].expand(L, E))
    running = (torch.arange(N)[None, :] < torch.tensor(counts)[:, None]).float()[..., None]
    fast_rows, slow_rows = bptt.agent_rows(so, times, envs, agents, counts), bptt.agent_rows(so, times, envs, agents)
    assert fast_rows.col_inv is not None and slow_rows.col_inv is None
    w = torch.randn(L, N, 18)
    for net, fn in ((actor, lambda r: bptt.actor_gates(actor, r, Ds)),
                    (critic, lambda r: bptt.critic_inputs(critic, r, swarm, col, Ds))):
        # WHEN the projection and its gradients are computed both ways (only running steps read)
        outs, grads = [], []
        for rows in (fast_rows, slow_rows):
            net.zero_grad()
            y = fn(rows) * running
            (y * w[..., : y.shape[-1]]).sum().backward()
            outs.append(y.detach())
            grads.append({k: p.grad.clone() for k, p in net.named_parameters() if p.grad is not None})
        # THEN they agree up to float rounding
        torch.testing.assert_close(outs[0], outs[1], rtol=1e-5, atol=1e-5)
        assert grads[0].keys() == grads[1].keys() and grads[0]
        for k in grads[0]:
            torch.testing.assert_close(grads[0][k], grads[1][k], rtol=1e-4, atol=1e-5, msg=k)
