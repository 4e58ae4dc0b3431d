"""The PPO maths as small pure functions: GAE, value normalisation, the clipped losses, entropy.

Nothing here knows about drones, worlds or networks: arrays in, arrays out. The numpy functions
(GAE, running value normalisation) run on rollout data; the torch ones (losses) run inside the
update and take an optional 0/1 `mask` so padded steps of a recurrent chunk count for nothing.
Each is tested against a plain loop in tests/test_ppo_*.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


# -- advantages -------------------------------------------------------------------------------


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_values: np.ndarray,
    gamma: float,
    lam: float,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a time-major rollout.

    rewards, values, dones: (T, ...) with dones[t] = 1 when the episode ended with step t (then
    nothing is bootstrapped from step t + 1). last_values: (...) the value of the state after
    step T − 1, used only where that step did not end its episode.
    Returns (advantages, returns) with returns = advantages + values (the value targets).

    mask: (T, ...) 1 for a real step, 0 for a no-op padded one (MAPPO's timeslot padding: its
    action is ignored and its reward is 0). A padded step is transparent: it only lets time pass,
    so the real step before k padded steps bootstraps from the next real step discounted by
    γ^(k+1), and λ counts real steps; the padded steps' own values are never used and their
    advantages are 0. An all-ones mask (or none) is the plain recursion, bit for bit.
    """
    if mask is not None and not np.all(mask):
        return _masked_gae(rewards, values, dones, last_values, gamma, lam, mask)
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    notdone = 1.0 - np.asarray(dones, dtype=np.float64)
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:])
    next_value = np.asarray(last_values, dtype=np.float64)
    for t in range(T - 1, -1, -1):  # a loop over time only; everything else is vectorised
        delta = rewards[t] + gamma * next_value * notdone[t] - values[t]
        running = delta + gamma * lam * notdone[t] * running
        adv[t] = running
        next_value = values[t]
    return adv, adv + values


def _masked_gae(rewards, values, dones, last_values, gamma, lam, mask):
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    real = np.broadcast_to(np.asarray(mask) > 0, rewards.shape)
    if np.any(rewards[~real] != 0):
        raise ValueError("a padded (masked) step carries a reward; padded steps must be no-ops with reward 0")
    notdone = 1.0 - np.asarray(dones, dtype=np.float64)
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:])
    next_value = np.asarray(last_values, dtype=np.float64) * np.ones(rewards.shape[1:])
    for t in range(T - 1, -1, -1):
        delta = rewards[t] + gamma * next_value * notdone[t] - values[t]
        step = delta + gamma * lam * notdone[t] * running
        adv[t] = np.where(real[t], step, 0.0)
        # a padded step passes (discounted) what lies after it to the real step before it
        running = np.where(real[t], step, gamma * notdone[t] * running)
        next_value = np.where(real[t], values[t], gamma * notdone[t] * next_value)
    return adv, adv + values


def standardise(x: np.ndarray, eps: float = 1e-5, mask: np.ndarray | None = None) -> np.ndarray:
    """(x − mean) / (std + eps) over all entries (MAPPO's advantage normalisation).

    With a 0/1 `mask` the mean and std are those of the real (mask 1) entries only and the
    masked entries come out 0; an all-ones mask gives exactly the unmasked result."""
    x = np.asarray(x, dtype=np.float64)
    if mask is None or np.all(mask):
        return (x - x.mean()) / (x.std() + eps)
    real = np.broadcast_to(np.asarray(mask) > 0, x.shape)
    if not real.any():
        return np.zeros_like(x)
    vals = x[real]
    return np.where(real, (x - vals.mean()) / (vals.std() + eps), 0.0)


# -- value normalisation ------------------------------------------------------------------------


@dataclass(frozen=True)
class RunningNorm:
    """MAPPO's ValueNorm as an immutable value: debiased exponential averages of x and x².

    After updates with batches b_1..b_k, mean = Σ w_i·mean(b_i) / Σ w_i with w_i = β^(k−i)(1 − β)
    (the same for x²); var = max(mean(x²) − mean², var_floor). With β close to 1 this is nearly the
    plain average over all batches seen, which is why MAPPO's default β = 0.99999 works.
    """

    mean_acc: float = 0.0
    mean_sq_acc: float = 0.0
    debias: float = 0.0
    beta: float = 0.99999
    eps: float = 1e-5
    var_floor: float = 1e-2

    def update(self, x: np.ndarray) -> "RunningNorm":
        x = np.asarray(x, dtype=np.float64)
        b = self.beta
        return RunningNorm(
            mean_acc=self.mean_acc * b + float(x.mean()) * (1.0 - b),
            mean_sq_acc=self.mean_sq_acc * b + float((x**2).mean()) * (1.0 - b),
            debias=self.debias * b + (1.0 - b),
            beta=b,
            eps=self.eps,
            var_floor=self.var_floor,
        )

    def stats(self) -> tuple[float, float]:
        """(mean, std) of what was seen; (0, sqrt(var_floor)) before any update."""
        d = max(self.debias, self.eps)
        mean = self.mean_acc / d
        var = max(self.mean_sq_acc / d - mean**2, self.var_floor)
        return mean, float(np.sqrt(var))

    def normalize(self, x):
        mean, std = self.stats()
        return (x - mean) / std

    def denormalize(self, x):
        mean, std = self.stats()
        return x * std + mean

    def state(self) -> dict[str, float]:
        return {"mean_acc": self.mean_acc, "mean_sq_acc": self.mean_sq_acc, "debias": self.debias}


class IdentityNorm:
    """value_norm = 'none': targets are the raw returns."""

    def update(self, x: np.ndarray) -> "IdentityNorm":
        return self

    def normalize(self, x):
        return x

    def denormalize(self, x):
        return x

    def state(self) -> dict[str, float]:
        return {}


# -- losses (torch) ----------------------------------------------------------------------------


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def clipped_surrogate_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    clip: float,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. 15 as a loss: −mean(min(ρ·A, clip(ρ, 1 − ε, 1 + ε)·A)), ρ = π/π_old.

    Also returns the fraction of clipped ratios and the approximate KL (mean of (ρ − 1) − log ρ,
    never negative), the usual health signals of a PPO update.
    """
    log_ratio = logp - old_logp
    ratio = torch.exp(log_ratio)
    surr1 = ratio * advantages
    surr2 = torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    loss = -masked_mean(torch.min(surr1, surr2), mask)
    with torch.no_grad():
        clipped = ((ratio - 1.0).abs() > clip).to(logp.dtype)
        kl = (ratio - 1.0) - log_ratio
        stats = {"clip_frac": float(masked_mean(clipped, mask)), "approx_kl": float(masked_mean(kl, mask))}
    return loss, stats


def huber(error: torch.Tensor, delta: float) -> torch.Tensor:
    """½e² inside ±δ, δ(|e| − ½δ) outside; δ = 0 means plain ½e².

    (MAPPO's own huber_loss gives 0 for e < −δ — an asymmetry we do not copy.)"""
    if delta <= 0:
        return 0.5 * error**2
    a = error.abs()
    return torch.where(a <= delta, 0.5 * error**2, delta * (a - 0.5 * delta))


def value_loss(
    values: torch.Tensor,
    old_values: torch.Tensor,
    targets: torch.Tensor,
    clip: float,
    huber_delta: float,
    clipped: bool = True,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The critic loss on normalised targets (the paper's Eq. 13 is its unclipped squared form).

    With `clipped` (MAPPO), the new value may move at most ±clip from the rollout's value before
    it counts in its favour: loss = mean(max(h(target − v), h(target − v_clipped))).
    """
    err = targets - values
    loss = huber(err, huber_delta)
    if clipped:
        v_clipped = old_values + torch.clamp(values - old_values, -clip, clip)
        loss = torch.max(loss, huber(targets - v_clipped, huber_delta))
    return masked_mean(loss, mask)


def categorical_entropy(logits: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean entropy −Σ π log π of the categorical distributions given by the last axis."""
    logp = torch.log_softmax(logits, dim=-1)
    ent = -(logp.exp() * logp).sum(-1)
    return masked_mean(ent, mask)
