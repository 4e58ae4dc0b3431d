"""Adam for the learner's CPU networks: `torch.optim.Adam`'s update, op for op, without torch.optim.

Why not `torch.optim.Adam` itself: its `Optimizer` imports `torch._dynamo` (and, in the CUDA
build, probes every device backend) on the first `add_param_group` and on every `step`, which
costs ≈ 1.2 s of CPU in every process that trains — a third of a learner service's start-up and
of a short `dorl train`. Nothing here compiles, so that import buys nothing.

What it reproduces: on CPU tensors, with `foreach`, `fused`, `capturable`, `amsgrad` and
`maximize` left at their defaults, torch runs `_single_tensor_adam`; `step` below is that
function's arithmetic in the same order, so parameters, moments and step counts are the same bits
(tests/test_learner_adam.py checks it against torch.optim.Adam over many steps, with and
without weight decay). `state_dict()` has torch's layout and `load_state_dict` reads torch's, so
checkpoints written before this module load unchanged, and the other way round.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch


class Adam:
    """Adam (Kingma & Ba) with L2 weight decay added to the gradient, as torch.optim.Adam."""

    def __init__(self, params: Iterable[torch.Tensor], lr: float, eps: float = 1e-8, weight_decay: float = 0.0,
                 betas: tuple[float, float] = (0.9, 0.999)) -> None:
        self.params = list(params)
        if not self.params:
            raise ValueError("Adam got an empty parameter list")
        if not (lr > 0 and eps > 0 and weight_decay >= 0 and all(0.0 <= b < 1.0 for b in betas)):
            raise ValueError(f"Adam: lr={lr}, eps={eps}, weight_decay={weight_decay}, betas={betas}")
        self.lr, self.eps, self.weight_decay = float(lr), float(eps), float(weight_decay)
        self.betas = (float(betas[0]), float(betas[1]))
        # per parameter: step (a float32 scalar tensor, as torch keeps it), exp_avg, exp_avg_sq
        self.state: list[dict[str, torch.Tensor] | None] = [None] * len(self.params)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None  # torch's default, set_to_none=True

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for i, param in enumerate(self.params):
            if param.grad is None:
                continue
            grad = param.grad
            st = self.state[i]
            if st is None:
                st = self.state[i] = {
                    "step": torch.tensor(0.0, dtype=torch.float32),
                    "exp_avg": torch.zeros_like(param, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(param, memory_format=torch.preserve_format),
                }
            exp_avg, exp_avg_sq, step_t = st["exp_avg"], st["exp_avg_sq"], st["step"]
            step_t += 1
            if self.weight_decay != 0:
                grad = grad.add(param, alpha=self.weight_decay)
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = step_t.item()
            bias_correction1 = 1 - beta1**step
            bias_correction2 = 1 - beta2**step
            step_size = self.lr / bias_correction1
            bias_correction2_sqrt = bias_correction2**0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(self.eps)
            param.addcdiv_(exp_avg, denom, value=-step_size)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam's layout: per-index state and one parameter group."""
        state = {i: {k: v.clone() for k, v in st.items()} for i, st in enumerate(self.state) if st is not None}
        group = {"lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": self.weight_decay,
                 "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
                 "differentiable": False, "fused": None, "decoupled_weight_decay": False,
                 "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Reads what `state_dict` (or torch.optim.Adam's) wrote, for the same parameters."""
        try:
            [group] = state_dict["param_groups"]
            ids = list(group["params"])
            saved = state_dict["state"]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not an Adam state: {err!r}") from None
        if len(ids) != len(self.params):
            raise ValueError(f"the saved optimizer has {len(ids)} parameters, this one {len(self.params)}")
        for k in ("amsgrad", "maximize"):
            if group.get(k):
                raise ValueError(f"the saved optimizer used {k}=True, which this Adam does not do")
        new: list[dict[str, torch.Tensor] | None] = [None] * len(self.params)
        for pos, (pid, param) in enumerate(zip(ids, self.params)):
            st = saved.get(pid)
            if st is None:
                continue
            avg, sq = st["exp_avg"], st["exp_avg_sq"]
            if avg.shape != param.shape or sq.shape != param.shape:
                raise ValueError(f"parameter {pos}: saved moments of shape {tuple(avg.shape)}, "
                                 f"the parameter is {tuple(param.shape)}")
            new[pos] = {"step": torch.as_tensor(st["step"], dtype=torch.float32).clone(),
                        "exp_avg": avg.to(param.dtype).clone(), "exp_avg_sq": sq.to(param.dtype).clone()}
        self.lr, self.eps = float(group["lr"]), float(group["eps"])
        self.weight_decay, self.betas = float(group["weight_decay"]), tuple(float(b) for b in group["betas"])
        self.state = new
