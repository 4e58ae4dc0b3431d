"""The PPO losses against loops over single samples."""

import math

import numpy as np
import pytest
import torch

from dorl_runtime.coordinator.ppo import categorical_entropy, clipped_surrogate_loss, huber, value_loss


def test_clipped_surrogate_matches_the_per_sample_formula():
    g = torch.Generator().manual_seed(0)
    logp = torch.randn(50, generator=g) * 0.3
    old = torch.randn(50, generator=g) * 0.3
    adv = torch.randn(50, generator=g)
    loss, stats = clipped_surrogate_loss(logp, old, adv, 0.2)
    terms, clipped = [], 0
    for lp, lo, a in zip(logp.tolist(), old.tolist(), adv.tolist()):
        r = math.exp(lp - lo)
        terms.append(min(r * a, min(max(r, 0.8), 1.2) * a))
        clipped += abs(r - 1) > 0.2
    assert float(loss) == pytest.approx(-np.mean(terms), rel=1e-5)
    assert stats["clip_frac"] == pytest.approx(clipped / 50)
    assert stats["approx_kl"] >= 0


def test_clipped_ratios_get_no_gradient_in_the_direction_of_the_advantage():
    old = torch.zeros(2)
    logp = torch.tensor([math.log(1.5), math.log(0.5)], requires_grad=True)
    adv = torch.tensor([1.0, -1.0])  # ratio 1.5 with A > 0 and 0.5 with A < 0: both clipped
    loss, _ = clipped_surrogate_loss(logp, old, adv, 0.2)
    loss.backward()
    assert torch.all(logp.grad == 0)


def test_mask_ignores_padded_steps():
    logp, old, adv = torch.tensor([0.1, 5.0]), torch.tensor([0.0, 0.0]), torch.tensor([1.0, 100.0])
    masked, _ = clipped_surrogate_loss(logp, old, adv, 0.2, mask=torch.tensor([1.0, 0.0]))
    alone, _ = clipped_surrogate_loss(logp[:1], old[:1], adv[:1], 0.2)
    assert float(masked) == pytest.approx(float(alone))


def ref_huber(e, d):
    return 0.5 * e * e if abs(e) <= d else d * (abs(e) - 0.5 * d)


@pytest.mark.parametrize("clipped", [True, False])
@pytest.mark.parametrize("delta", [0.0, 0.5, 10.0])
def test_value_loss_matches_the_per_sample_formula(clipped, delta):
    g = torch.Generator().manual_seed(1)
    v, old, tgt = torch.randn(40, generator=g), torch.randn(40, generator=g), torch.randn(40, generator=g) * 2
    got = float(value_loss(v, old, tgt, 0.2, delta, clipped))
    terms = []
    for vi, oi, ti in zip(v.tolist(), old.tolist(), tgt.tolist()):
        h = (lambda e: 0.5 * e * e) if delta == 0 else (lambda e: ref_huber(e, delta))
        loss = h(ti - vi)
        if clipped:
            vc = oi + min(max(vi - oi, -0.2), 0.2)
            loss = max(loss, h(ti - vc))
        terms.append(loss)
    assert got == pytest.approx(np.mean(terms), rel=1e-5)


def test_huber_is_symmetric():
    e = torch.tensor([-20.0, -1.0, 1.0, 20.0])
    h = huber(e, 10.0)
    assert h[0] == h[3] and h[1] == h[2] and float(h[0]) == pytest.approx(10 * (20 - 5))


def test_entropy_matches_the_loop_and_is_maximal_for_uniform_logits():
    logits = torch.tensor([[0.0] * 9, [5.0] + [0.0] * 8])
    ent = float(categorical_entropy(logits))
    ref = []
    for row in logits.tolist():
        p = np.exp(row) / np.exp(row).sum()
        ref.append(-(p * np.log(p)).sum())
    assert ent == pytest.approx(np.mean(ref), rel=1e-6)
    assert float(categorical_entropy(logits[:1])) == pytest.approx(math.log(9), rel=1e-6)


def _loss_inputs(n=60, seed=4):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 9, generator=g), torch.randn(n, generator=g) * 0.3, torch.randn(n, generator=g),
            torch.randn(n, generator=g), torch.randn(n, generator=g), torch.randn(n, generator=g))


def test_an_all_ones_mask_gives_exactly_the_unmasked_losses():
    logits, old_logp, adv, v, old_v, tgt = _loss_inputs()
    logp = torch.log_softmax(logits, -1)[:, 0]
    ones = torch.ones(len(adv))
    assert torch.equal(clipped_surrogate_loss(logp, old_logp, adv, 0.2, ones)[0],
                       clipped_surrogate_loss(logp, old_logp, adv, 0.2)[0])
    assert torch.equal(value_loss(v, old_v, tgt, 0.2, 10.0, True, ones), value_loss(v, old_v, tgt, 0.2, 10.0, True))
    assert torch.equal(categorical_entropy(logits, ones), categorical_entropy(logits))


def test_masked_steps_get_no_gradient_and_do_not_change_the_losses():
    logits, old_logp, adv, v, old_v, tgt = _loss_inputs()
    mask = (torch.arange(len(adv)) % 3 != 0).float()
    logits.requires_grad_(True)
    v.requires_grad_(True)
    logp = torch.log_softmax(logits, -1)[:, 0]
    total = (clipped_surrogate_loss(logp, old_logp, adv, 0.2, mask)[0] + value_loss(v, old_v, tgt, 0.2, 10.0, True, mask)
             - 0.01 * categorical_entropy(logits, mask))
    total.backward()
    assert torch.all(logits.grad[mask == 0] == 0) and torch.all(v.grad[mask == 0] == 0)
    # the same losses as on the real steps alone
    keep = mask > 0
    alone = (clipped_surrogate_loss(logp[keep], old_logp[keep], adv[keep], 0.2)[0]
             + value_loss(v[keep], old_v[keep], tgt[keep], 0.2, 10.0, True) - 0.01 * categorical_entropy(logits[keep]))
    assert float(total.detach()) == pytest.approx(float(alone.detach()), rel=1e-6)
