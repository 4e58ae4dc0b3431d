"""Small I-EPOS datasets written to disk, for swarm tests and benchmarks.

Plans look like drone plans: 0/1 vectors with a few ones (cells × minutes sensed), a cost per
plan, and a goal of small counts. Files follow the reference's format, so `dorl epos run
--dataset` and `dorl swarm up --dataset` read the same bytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_dataset(folder: str | Path, agents: int, plans: int = 8, dim: int = 64, ones: int = 6,
                  seed: int = 0) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for a in range(agents):
        lines = []
        for _ in range(plans):
            v = np.zeros(dim, dtype=np.int64)
            v[rng.choice(dim, size=min(ones, dim), replace=False)] = 1
            cost = round(float(rng.uniform(0.05, 0.75)), 6)
            lines.append(f"{cost}:" + ",".join(str(int(x)) for x in v))
        (folder / f"agent_{a}.plans").write_text("\n".join(lines) + "\n", encoding="utf-8")
    goal = rng.poisson(agents * ones / dim, size=dim)
    (folder / "goal.target").write_text(",".join(str(int(x)) for x in goal) + "\n", encoding="utf-8")
    return folder
