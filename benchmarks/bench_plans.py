"""Plan generation speed: 64 drones × 9 groups × 64 plans on the basic 8×8 grid (target ≤ 0.5 s)."""

import time

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.plan_generation import PlanGenerator


def main() -> None:
    cfg = ScenarioConfig(drones=64)
    gen = PlanGenerator(cfg)
    stations = np.arange(cfg.drones) % cfg.stations
    rng = np.random.default_rng(0)
    gen.generate(stations, rng)  # warm caches
    times = []
    for _ in range(10):
        t = time.perf_counter()
        book = gen.generate(stations, rng)
        times.append(time.perf_counter() - t)
    print(f"plan generation: {book.total} plans ({cfg.drones} drones × 9 groups × {cfg.plans.per_group})")
    print(f"  median {np.median(times) * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms (target ≤ 500 ms)")
    print(f"  {book.ones.size / book.total:.1f} ones per plan on average (sparse N×S = {64 * 30})")


if __name__ == "__main__":
    main()
