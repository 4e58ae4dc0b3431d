"""The one learner configuration: every PPO and training-loop knob, documented.

Values come from the paper where it gives them (§6.1: clip ε = 0.2, γ = 0.95, minibatch
H = 64, a recurrent network of 2 × 64 tanh units in actor and critic, 5 000 episodes) and from
the MAPPO reference (github.com/marlbenchmark/on-policy, `onpolicy/config.py`) where it is
silent: Adam at 5e-4 with ε = 1e-5, GAE λ = 0.95, entropy 0.01, value coefficient 1, clipped
Huber value loss (δ = 10), running value normalisation (β = 0.99999), gradient norm 10, layer
norm on the inputs, orthogonal init with gain 0.01 on the action head, recurrent chunks of 10.
Where we depart from the reference the field's description says so and why.

A bad value is refused with a `ConfigError` naming the field, the value and what is allowed,
like `dorl_runtime.config` does for the scenario.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dorl_runtime.config import ConfigError, _format_validation

# a run folder's checkpoint; here, not in trainer.py, so that commands which only check for it
# (`swarm train`, `learner`) do not import torch
CHECKPOINT_FILE = "checkpoint.pt"


class LearnerConfig(BaseModel):
    """PPO with centralised training and decentralised execution (MAPPO-style, §5.5)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    # -- budget and seeds ------------------------------------------------------------------
    episodes: int = Field(5000, ge=1, le=10_000_000, description="Training episodes E (§6.1: 5 000).")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="Seed of network init, action sampling, minibatch order and episode starts.")
    envs: int = Field(
        8, ge=1, le=1024,
        description="Worlds stepped side by side per rollout = episodes per PPO update (MAPPO: "
        "n_rollout_threads). 8 episodes of 8 periods are exactly one H = 64 minibatch.",
    )
    workers: int = Field(
        2, ge=0, le=64,
        description="Worker processes stepping the worlds (0: in the training process). Changes "
        "speed only, never results.",
    )

    # -- optimiser --------------------------------------------------------------------------
    lr: float = Field(5e-4, gt=0, le=1.0, description="Actor Adam learning rate (MAPPO: 5e-4).")
    critic_lr: float = Field(5e-4, gt=0, le=1.0, description="Critic Adam learning rate (MAPPO: 5e-4).")
    adam_eps: float = Field(1e-5, gt=0, le=1.0, description="Adam epsilon (MAPPO opti_eps: 1e-5).")
    weight_decay: float = Field(0.0, ge=0, le=1.0, description="Adam weight decay (MAPPO: 0).")
    max_grad_norm: float = Field(10.0, gt=0, le=1e6, description="Clip each network's gradient to this L2 norm (MAPPO: 10).")

    # -- PPO ------------------------------------------------------------------------------
    epochs: int = Field(
        5, ge=1, le=100,
        description="PPO epochs over each rollout. MAPPO's default is 15; 5 (its choice for hard "
        "SMAC maps) keeps 5 000 episodes inside the 10-minute budget on 2 cores.",
    )
    minibatch: int = Field(
        64, ge=1, le=1_000_000,
        description="H: joint transitions (one period of the whole swarm) per minibatch, so H·U "
        "agent transitions (§6.1 and the 1/(H·U) of Eqs. 13-15). A rollout of envs·periods "
        "joint transitions gives max(1, round(envs·periods / H)) minibatches.",
    )
    chunk_length: int = Field(
        10, ge=1, le=10_000,
        description="Recurrent training chunk in steps (MAPPO data_chunk_length: 10); chunks start "
        "from the hidden state stored in the rollout. Episodes of T ≤ 10 periods train whole.",
    )
    recurrent_kernel: Literal["auto", "torch", "bptt"] = Field(
        "auto",
        description="How the update computes the GRUs: 'torch' = nn.GRU + autograd; 'bptt' = the "
        "same networks and gradients (up to float rounding) with a hand-written backward through "
        "time, packed chunks that skip padded steps and a per-segment input projection "
        "(coordinator/bptt.py), about 2x faster on MAPPO's 240-step episodes. 'auto': bptt for "
        "MAPPO, torch for DO-RL (whose results it keeps bit for bit).",
    )
    clip: float = Field(0.2, gt=0, lt=1, description="PPO ratio clip ε (§6.1: 0.2).")
    gamma: float = Field(0.95, ge=0, le=1, description="Discount factor γ (§6.1: 0.95).")
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE λ (MAPPO: 0.95).")
    entropy_coef: float = Field(0.01, ge=0, le=10, description="Entropy bonus coefficient (MAPPO: 0.01).")
    value_coef: float = Field(1.0, gt=0, le=100, description="Value loss coefficient (MAPPO: 1).")
    value_clip: bool = Field(True, description="Clip the value update to ±clip around the rollout's value (MAPPO: on).")
    huber_delta: float = Field(
        10.0, ge=0, le=1e6, description="Huber δ of the value loss on normalised targets; 0 = squared error (MAPPO: 10)."
    )
    value_norm: Literal["running", "none"] = Field(
        "running",
        description="Value-target normalisation: 'running' = MAPPO's ValueNorm (debiased running "
        "mean/var), 'none' = raw returns. PopArt (off in MAPPO by default) is not offered.",
    )
    value_norm_beta: float = Field(0.99999, gt=0, lt=1, description="ValueNorm running-average weight β (MAPPO: 0.99999).")
    normalize_advantages: bool = Field(True, description="Standardise advantages over each rollout (MAPPO: on).")
    reward_mode: Literal["individual", "team"] = Field(
        "individual",
        description="'individual': drone u learns from its own r_u = Eff + Acc − E_u (§5.1, SPEC §4); "
        "'team': every drone learns from the mean over drones, Eff + Acc − mean_u E_u, the objective "
        "of Eq. 7 (where a drone's own energy weighs 1/U, not 1). Either applies to the rewards the "
        "world computes, whose credit is the scenario's `reward.credit`.",
    )

    # -- networks -------------------------------------------------------------------------
    hidden: int = Field(64, ge=1, le=4096, description="GRU units per layer W (§6.1: 64).")
    layers: int = Field(2, ge=1, le=8, description="Stacked GRU layers (§6.1: two hidden layers).")
    feature_norm: bool = Field(True, description="Layer norm on the network inputs (MAPPO use_feature_normalization: on).")
    agent_id: bool = Field(
        False,
        description="Append the drone's one-hot id to its observation (SPEC §4: if it helps). Off "
        "keeps one policy usable for any swarm size on the same map.",
    )
    head_gain: float = Field(0.01, gt=0, le=10, description="Orthogonal-init gain of the 9-logit action head (MAPPO gain: 0.01).")

    # -- the swarm's learner service (`dorl learner`, `dorl swarm train`) ---------------------
    max_staleness: int = Field(
        2, ge=0, le=1_000_000,
        description="Asynchronous swarm training: a transition a drone took with weights more than "
        "this many versions older than the learner's newest is dropped (counted), so an update "
        "learns from a policy near the one it changes. 0 keeps only the newest version's. Unused "
        "in-process and in sync mode (there every transition acts with the newest weights).",
    )

    # -- evaluation, logs, checkpoints --------------------------------------------------------
    eval_interval: int = Field(250, ge=0, le=10_000_000, description="Evaluate every this many training episodes (0: never during training).")
    eval_episodes: int = Field(8, ge=1, le=10_000, description="Evaluation-split episodes per evaluation (greedy actions, fixed seeds 0..n-1).")
    checkpoint_interval: int = Field(250, ge=1, le=10_000_000, description="Write the resumable checkpoint every this many episodes (and at the end).")
    torch_threads: int = Field(
        1, ge=1, le=256,
        description="torch intra-op threads; keep it equal across --resume for bit-identical results. "
        "1: more threads speed the PPO update up on an idle machine (5.1 s instead of 7.1 s per "
        "300 episodes with 2), but torch's OpenMP threads spin after each policy call and steal the "
        "workers' cores during rollouts: on a loaded 2-core machine training ran 10× slower.",
    )
    update_threads: int = Field(
        2, ge=1, le=2,
        description="Threads of the bptt kernel's update (MAPPO): 2 runs the critic's minibatch steps "
        "beside the actor's, each thread on one core without OpenMP barriers (update ~1.5× faster "
        "on 2 cores, no slower on a loaded machine); results do not depend on it. Unused by the "
        "torch kernel (DO-RL).",
    )


def build_learner_config(data: dict[str, Any], source: str = "<dict>") -> LearnerConfig:
    try:
        return LearnerConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation(err, source).replace("configuration", "learner configuration", 1)) from None


def learner_overrides(config: LearnerConfig, overrides: dict[str, Any], source: str = "command line") -> LearnerConfig:
    unknown = sorted(set(overrides) - set(LearnerConfig.model_fields))
    if unknown:
        raise ConfigError(
            f"invalid learner configuration ({source}):\n  {unknown[0]}: unknown field "
            f"(known: {', '.join(LearnerConfig.model_fields)})"
        )
    return build_learner_config({**config.model_dump(), **overrides}, source)
