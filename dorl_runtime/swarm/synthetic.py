"""Small I-EPOS datasets written to disk, for swarm tests and benchmarks.

Plans look like drone plans: 0/1 vectors with a few ones (cells × minutes sensed), a cost per
plan, and a goal of small counts. Files follow the reference's format, so `dorl epos run
--dataset` and `dorl swarm up --dataset` read the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dorl_runtime.epos.dataset import write_dataset


def write_synthetic_dataset(folder: str | Path, agents: int, plans: int = 8, dim: int = 64, ones: int = 6,
                            seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    by_agent = {}
    for a in range(agents):
        values = np.zeros((plans, dim), dtype=np.int64)
        costs = np.zeros(plans)
        for l in range(plans):
            values[l, rng.choice(dim, size=min(ones, dim), replace=False)] = 1
            costs[l] = round(float(rng.uniform(0.05, 0.75)), 6)
        by_agent[a] = (values, costs)
    goal = rng.poisson(agents * ones / dim, size=dim)
    return write_dataset(folder, by_agent, goal, target_name="goal.target")
