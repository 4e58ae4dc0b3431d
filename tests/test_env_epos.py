"""EPOS as the world's plan selector, on the shipped dense testbed."""

import numpy as np
from pettingzoo.test import parallel_api_test

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.parallel import DroneSensingEnv
from dorl_runtime.env.selection import RandomSelector, aggregate
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import World
from dorl_runtime.epos.selector import EposSelector

CFG = ScenarioConfig(drones=8, periods=3, plans={"per_group": 32})


def test_default_env_uses_epos_and_passes_the_api_test():
    tb = load_testbed("dense")
    env = DroneSensingEnv(CFG, tb.values, EposSelector.from_config(CFG.epos))
    assert isinstance(env.world.selector, EposSelector)
    parallel_api_test(env, num_cycles=4)


def test_epos_matches_the_target_better_than_random_choices():
    tb = load_testbed("dense")
    w = World(CFG, tb.values, EposSelector())
    w.reset(seed=1)
    acts = np.arange(CFG.drones) % 9
    book = w.plans(acts)
    cands = [book.candidates(u, int(a)) for u, a in enumerate(acts)]
    goal = w.target.ravel().astype(float)

    def rmse(idx):
        return float(np.sqrt(np.mean((aggregate(cands, idx) - goal) ** 2)))

    epos = EposSelector().select(cands, goal, seed=3)
    rand = [rmse(RandomSelector().select(cands, goal, seed=s).indices) for s in range(20)]
    assert rmse(epos.indices) <= min(rand)
    assert epos.info  # the selector reports what it measured (costs, messages)
    out = w.step(acts)
    assert out.selection and out.metrics.efficiency > 0
