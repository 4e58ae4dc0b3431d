"""One environment period with 16 drones on the shipped dense testbed, per selector."""

import time

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.selection import SequentialGreedySelector
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import World
from dorl_runtime.env.baselines import greedy_execution
from dorl_runtime.epos.selector import EposSelector


def selectors():
    return {"sequential-greedy": SequentialGreedySelector(), "epos": EposSelector()}


def main() -> None:
    cfg = ScenarioConfig(drones=16, periods=8)
    tb = load_testbed("dense")
    rng = np.random.default_rng(0)
    for name, sel in selectors().items():
        w = World(cfg, tb.values, sel)
        times = []
        for ep in range(3):
            w.reset(seed=ep)
            while not w.done:
                t = time.perf_counter()
                w.step(rng.integers(0, 9, cfg.drones))
                times.append(time.perf_counter() - t)
        print(f"env period, 16 drones, selector {name}: median {np.median(times) * 1e3:.1f} ms "
              f"(plan generation for the next period included)")
    w = World(cfg, tb.values)
    times = []
    w.reset(seed=0)
    while not w.done:
        t = time.perf_counter()
        w.execute(greedy_execution(w))
        times.append(time.perf_counter() - t)
    print(f"env period, 16 drones, greedy baseline: median {np.median(times) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
