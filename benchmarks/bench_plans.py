"""Plan generation speed on the basic 8×8 grid (target ≤ 0.5 s for 64 drones × 9 groups × 64 plans).

Three ways, for 64 drones and for the basic scenario's 16:
  - all nine groups from one shared generator (the world before per-drone streams);
  - all nine groups, each drone from its own stream;
  - only each drone's chosen group, from its own stream (what `World.step` does now; the
    streams are built inside the timing) — the figure behind "1 group instead of 9".

    python benchmarks/bench_plans.py
"""

import time
from collections.abc import Callable

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.plan_generation import PlanBook, PlanGenerator
from dorl_runtime.env.streams import PLANS, drone_stream


def timed(fn: Callable[[int], PlanBook], repeats: int = 10) -> tuple[float, float, PlanBook]:
    """(median s, min s, last book) of fn(repeat index)."""
    book = fn(-1)  # warm caches
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        book = fn(r)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), min(times), book


def bench(drones: int) -> None:
    cfg = ScenarioConfig(drones=drones, plans={"per_group": 64})
    gen = PlanGenerator(cfg)
    stations = np.arange(drones) % cfg.stations
    actions = np.arange(drones) % 9
    shared = np.random.default_rng(0)

    def streams(r: int) -> list[np.random.Generator]:
        return [drone_stream(0, u, r + 1, PLANS) for u in range(drones)]

    rows = [
        ("all 9 groups, one shared generator", lambda r: gen.generate(stations, shared)),
        ("all 9 groups, per-drone streams", lambda r: gen.generate(stations, streams(r))),
        ("chosen group, per-drone streams", lambda r: gen.period_plans(0, r + 1, stations, actions)),
    ]
    print(f"{drones} drones × {cfg.plans.per_group} plans per group:")
    medians = []
    for name, fn in rows:
        med, best, book = timed(fn)
        medians.append(med)
        print(f"  {name:<36} {book.total:6d} plans: median {med * 1e3:7.1f} ms, min {best * 1e3:7.1f} ms, "
              f"{book.ones.size / book.total:.1f} ones per plan")
    print(f"  chosen group vs all nine: {medians[0] / medians[2]:.1f}× faster (shared-generator all-nine baseline)")


def main() -> None:
    bench(64)  # the target: ≤ 500 ms for all nine groups
    bench(16)


if __name__ == "__main__":
    main()
