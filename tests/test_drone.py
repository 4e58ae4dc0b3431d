"""A drone's own period logic (agent/drone.py) reproduces the in-process World exactly.

U brains, each knowing only its own state, the episode's public prior and what the swarm summed,
are driven through an episode beside `run_episode` on the in-process World: the observations,
directions, plans, EPOS selections, rewards and the world's metrics must be the same numbers.
The EPOS selection and the observation round run in process here (the same cores the agents
run over Zenoh); tests/test_swarm_fly.py checks the same over real processes.
"""

from __future__ import annotations

import numpy as np
import pytest

from dorl_runtime.agent.drone import DroneBrain, DroneError
from dorl_runtime.agent.world_protocol import EpisodeStart
from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.episodes import run_episode
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.env.world import PREDICTION_LAGS, Execution, World
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.problem import EposProblem
from dorl_runtime.epos.selector import EposSelector
from dorl_runtime.methods.evaluation import shipped_checkpoint
from dorl_runtime.policy.numpy_policy import NumpyPolicy, PolicyRunner

CFG = ScenarioConfig(drones=5, periods=3, split="eval")


@pytest.fixture(scope="module")
def values() -> np.ndarray:
    return load_testbed("dense").values


def episode_start(world: World, episode: int, seed: int) -> EpisodeStart:
    """What the world service sends at an episode's start (world/core.py builds the same)."""
    world.reset(seed=seed)
    hist = np.maximum(world.start - 1 - np.arange(PREDICTION_LAGS), 0)
    return EpisodeStart(episode, seed, world.start, world.cfg.periods, tuple(range(world.U)),
                        world.values[hist].astype(np.float64), world.coef)


def fly_in_process(cfg: ScenarioConfig, values: np.ndarray, method: str, seed: int, policy=None):
    """Every drone's brain through one episode; EPOS and the observation round in process; the
    world's truth from World.execute. Returns (outcomes, observations, rewards) per period."""
    truth = World(cfg, values, generate_plans=False)
    start = episode_start(truth, 0, seed)
    brains = [DroneBrain(cfg, u, method, policy) for u in range(cfg.drones)]
    for b in brains:
        b.reset(start)
    outcomes, observations, rewards = [], [], []
    for _ in range(cfg.periods):
        decisions = [b.decide() for b in brains]
        observations.append(np.stack([d.obs for d in decisions]))
        selected = [None] * cfg.drones
        if method != "greedy":
            plans = tuple(b.candidates() for b in brains)
            configs = {b.epos_config() for b in brains}
            assert len(configs) == 1, "every drone must run the period's EPOS with one configuration"
            goals = [b.goal() for b in brains]
            assert all(np.array_equal(goals[0], g) for g in goals), "every drone holds the same target"
            res = run_fast(EposProblem(plans=plans, goal=goals[0]), configs.pop())
            selected = list(res.final)
        flights = [b.flight(s) for b, s in zip(brains, selected)]
        V = truth.values[truth.period].astype(np.float64).ravel()
        own = [b.observation_plan(V[f.ones]) for b, f in zip(brains, flights)]
        totals = sum(p.vector(0) for p in own)
        outcomes.append(truth.execute(Execution(tuple(f.ones for f in flights), np.array([f.cost for f in flights]),
                                                np.array([f.dest for f in flights]), tuple(f.visits for f in flights))))
        rewards.append(np.array([b.land(totals) for b in brains]))
    return outcomes, observations, rewards


def in_process(cfg, values, method, seed, policy=None):
    world = World(cfg, values, EposSelector.from_config(cfg.epos), random_destinations=method == "epos")
    seen = []
    if method == "do-rl":
        runner = PolicyRunner(policy, cfg.drones)

        def act(obs):
            seen.append(obs)
            return runner(obs)

        res = run_episode(world, "policy", seed=seed, policy=act)
    else:
        res = run_episode(world, {"epos": "random-directions", "greedy": "greedy"}[method], seed=seed)
    return res.outcomes, seen


@pytest.mark.parametrize("method", ["do-rl", "epos", "greedy"])
def test_brains_fly_the_in_process_episode(values, method):
    policy = NumpyPolicy.load(shipped_checkpoint("do-rl")) if method == "do-rl" else None
    got, obs, rewards = fly_in_process(CFG, values, method, seed=3, policy=policy)
    want, want_obs = in_process(CFG, values, method, seed=3, policy=policy)
    assert len(got) == len(want) == CFG.periods
    for t, (g, w) in enumerate(zip(got, want)):
        assert g.metrics == w.metrics, f"period {t}"
        assert np.array_equal(g.aggregate, w.aggregate)
        assert np.array_equal(g.dest, w.dest)
        assert np.array_equal(rewards[t], w.rewards), f"period {t}: each drone's own reward"
        assert all(np.array_equal(a, b) for a, b in zip(g.visits, w.visits))
    for t, o in enumerate(want_obs):
        assert np.array_equal(obs[t], o), f"period {t}: a drone's observation is its row of the World's"


def test_observation_round_as_a_tree_run_sums_exactly(values):
    """The observation round is an EPOS run of one plan per drone and one iteration: its global
    response is the plain sum of what the drones sensed, counts and values, exactly."""
    truth = World(CFG, values, generate_plans=False)
    start = episode_start(truth, 0, 1)
    brains = [DroneBrain(CFG, u, "epos") for u in range(CFG.drones)]
    for b in brains:
        b.reset(start)
        b.decide()
    plans = tuple(b.candidates() for b in brains)
    res = run_fast(EposProblem(plans=plans, goal=brains[0].goal()), brains[0].epos_config())
    flights = [b.flight(s) for b, s in zip(brains, res.final)]
    V = truth.values[truth.period].astype(np.float64).ravel()
    own = tuple(b.observation_plan(V[f.ones]) for b, f in zip(brains, flights))
    round_ = run_cores(EposProblem(plans=own, goal=brains[0].observation_goal()), brains[0].observation_config())
    assert round_.iterations == 1
    assert np.array_equal(round_.global_response, sum(p.vector(0) for p in own))


def test_a_drone_refuses_what_is_out_of_order(values):
    truth = World(CFG, values, generate_plans=False)
    start = episode_start(truth, 0, 0)
    b = DroneBrain(CFG, 1, "epos")
    with pytest.raises(DroneError, match="no episode"):
        b.decide()
    b.reset(start)
    with pytest.raises(DroneError, match="no decision"):
        b.candidates()
    b.decide()
    with pytest.raises(DroneError, match="before candidates"):
        b.flight(0)
    with pytest.raises(DroneError, match="not flown"):
        b.land(np.zeros(2 * CFG.grid.cells * CFG.timeslots))
    with pytest.raises(ValueError, match="not one of the scenario's 5 drones"):
        DroneBrain(CFG, 5, "epos")
    with pytest.raises(ValueError, match="needs a policy"):
        DroneBrain(CFG, 0, "do-rl")
