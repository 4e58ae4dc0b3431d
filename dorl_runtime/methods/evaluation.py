"""What every method's evaluation shares: the request it answers, the error it raises, and where
a learning method finds its policy file.

An evaluation turns an `EvalRequest` (scenario, testbed values, seeds, optional checkpoint,
selector) into one episode result per seed on the evaluation split; `registry.evaluate`
summarises them as SPEC §2 metrics, mean and std over seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.policy.numpy_policy import PolicyFileError

SHIPPED_CHECKPOINTS = "checkpoints"


class MethodError(ValueError):
    """A method cannot run as asked (unknown, missing selector, unusable checkpoint)."""


@dataclass(frozen=True)
class EvalRequest:
    cfg: ScenarioConfig  # split is forced to 'eval'
    values: np.ndarray
    seeds: tuple[int, ...]
    checkpoint: Path | None = None
    selector: str = "auto"
    options: dict[str, Any] = field(default_factory=dict)

    def eval_cfg(self) -> ScenarioConfig:
        return self.cfg.model_copy(update={"split": "eval"})


def shipped_checkpoint(method: str) -> Path:
    """The policy this package ships for `method` (trained by `dorl train`, see docs/learning.md,
    "Convergence and what was learned")."""
    p = Path(str(resources.files("dorl_runtime.methods").joinpath(SHIPPED_CHECKPOINTS, f"{method}.npz")))
    if not p.is_file():
        raise MethodError(f"no shipped checkpoint for {method!r} ({p}); pass --checkpoint FILE")
    return p


def resolve_policy_path(path: Path | None, method: str) -> Path:
    """A policy .npz from --checkpoint: a file, a training run folder (its policy.npz) or, when
    absent, the shipped one."""
    if path is None:
        return shipped_checkpoint(method)
    if path.is_dir():
        path = path / "policy.npz"
    if path.suffix == ".pt":
        raise PolicyFileError(
            f"{path} is a resumable training checkpoint; evaluate the policy.npz next to it (or the run folder)"
        )
    return path
