"""Running whole episodes of a method in the World and summarising their metrics."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dorl_runtime.env.baselines import greedy_execution, random_directions
from dorl_runtime.env.metrics import METRIC_NAMES
from dorl_runtime.env.world import PeriodOutcome, World


@dataclass(frozen=True)
class EpisodeResult:
    method: str
    seed: int
    outcomes: tuple[PeriodOutcome, ...]

    def mean_metrics(self) -> dict[str, float]:
        """Each metric averaged over the episode's periods (Eq. 7 averages over periods too)."""
        return {
            name: float(np.mean([getattr(o.metrics, name) for o in self.outcomes])) for name in METRIC_NAMES
        }

    def station_energy_j(self) -> np.ndarray:
        return np.sum([o.station_energy_j for o in self.outcomes], axis=0)


def run_episode(world: World, method: str, seed: int, policy: Callable | None = None) -> EpisodeResult:
    """Run one episode. Methods: 'greedy' (no coordination); 'random-directions' (random
    direction per drone, plans chosen by the world's selector); 'policy' (directions from
    `policy(observations) -> actions`)."""
    world.reset(seed=seed)
    outcomes = []
    while not world.done:
        if method == "greedy":
            outcomes.append(world.execute(greedy_execution(world)))
        elif method == "random-directions":
            outcomes.append(world.step(random_directions(world, seed, world.t)))
        elif method == "policy" and policy is not None:
            outcomes.append(world.step(policy(world.observations())))
        else:
            raise ValueError(f"unknown method {method!r}")
    return EpisodeResult(method, seed, tuple(outcomes))


def summarise(results: list[EpisodeResult]) -> dict[str, dict[str, float]]:
    """Mean and std over seeds of each metric's episode mean."""
    return summarise_means([r.mean_metrics() for r in results])


def summarise_means(per_seed: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and (population) std over episodes of each metric's episode mean, from the means
    alone: what `dorl evaluate`, the trainer's evaluations and `dorl swarm fly` (whose means come
    from the world service) all print."""
    return {
        name: {
            "mean": float(np.mean([m[name] for m in per_seed])),
            "std": float(np.std([m[name] for m in per_seed])),
        }
        for name in METRIC_NAMES
    }
