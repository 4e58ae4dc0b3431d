"""coordinator/adam.py against torch.optim.Adam: the same bits, step for step, and each reads the
other's state_dict (checkpoints written before the module load unchanged)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from dorl_runtime.coordinator.adam import Adam


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*shape, generator=g).requires_grad_() for shape in [(16, 8), (16,), (3, 16), (1,)]]


def _grads(seed: int, steps: int, like: list[torch.Tensor]) -> list[list[torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    # wide magnitudes, and now and then a parameter without a gradient (skipped, as torch does)
    return [[None if (s + i) % 7 == 3 else torch.randn(p.shape, generator=g) * 10.0 ** (s % 5 - 2)
             for i, p in enumerate(like)] for s in range(steps)]


def _run(opt, params, grads) -> None:
    for step in grads:
        opt.zero_grad()
        for p, g in zip(params, step):
            p.grad = None if g is None else g.clone()
        opt.step()


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("weight_decay", [0.0, 0.01])
def test_the_same_bits_as_torch_adam(weight_decay):
    ours, theirs = _params(0), _params(0)
    grads = _grads(1, 60, ours)
    _run(Adam(ours, lr=5e-4, eps=1e-5, weight_decay=weight_decay), ours, grads)
    _run(torch.optim.Adam(theirs, lr=5e-4, eps=1e-5, weight_decay=weight_decay), theirs, grads)
    assert _same(ours, theirs)
    assert not _same(ours, _params(0)), "the parameters moved"


def test_each_reads_the_others_state_and_goes_on_identically():
    a, b, c = _params(2), _params(2), _params(2)
    grads = _grads(3, 40, a)
    ta, ob, tc = torch.optim.Adam(a, lr=1e-3, eps=1e-5), Adam(b, lr=1e-3, eps=1e-5), torch.optim.Adam(c, lr=1e-3, eps=1e-5)
    for opt, ps in ((ta, a), (ob, b), (tc, c)):
        _run(opt, ps, grads[:20])
    # torch's state into ours, ours into torch; then both go on beside an uninterrupted torch Adam
    ours = Adam(a, lr=9.0, eps=1.0)
    ours.load_state_dict(ta.state_dict())
    assert ours.lr == 1e-3 and ours.eps == 1e-5, "the saved hyper-parameters come back, as torch does"
    theirs = torch.optim.Adam(b, lr=9.0, eps=1.0)
    theirs.load_state_dict(ob.state_dict())
    _run(ours, a, grads[20:])
    _run(theirs, b, grads[20:])
    _run(tc, c, grads[20:])
    assert _same(a, c) and _same(b, c)


def test_a_state_for_other_parameters_is_refused():
    opt = Adam(_params(0), lr=1e-3)
    with pytest.raises(ValueError, match="3 parameters, this one 4"):
        opt.load_state_dict(torch.optim.Adam(_params(0)[:3], lr=1e-3).state_dict())
    other = [torch.zeros(2, 2, requires_grad=True) for _ in range(4)]
    donor = Adam(other, lr=1e-3)
    for p in other:
        p.grad = torch.ones(2, 2)
    donor.step()
    with pytest.raises(ValueError, match=r"parameter 0: saved moments of shape \(2, 2\)"):
        opt.load_state_dict(donor.state_dict())
    with pytest.raises(ValueError, match="not an Adam state"):
        opt.load_state_dict({"state": {}})


def test_training_does_not_import_torch_dynamo():
    # the reason for the module: torch.optim imports torch._dynamo (≈ 1.2 s) on first use
    code = ("import sys, torch; from dorl_runtime.coordinator.adam import Adam; "
            "p = torch.zeros(3, requires_grad=True); o = Adam([p], lr=1e-3); p.sum().backward(); o.step(); "
            "from dorl_runtime.coordinator.learner import PPOLearner; "
            "sys.exit(1 if 'torch._dynamo' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
