"""The period-level world and its PettingZoo ParallelEnv."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.baselines import greedy_execution
from dorl_runtime.env.episodes import run_episode, summarise
from dorl_runtime.env.parallel import DroneSensingEnv
from dorl_runtime.env.selection import RandomSelector, SequentialGreedySelector, aggregate
from dorl_runtime.env.streams import epos_seed
from dorl_runtime.env.world import World, WorldError
from dorl_runtime.epos.selector import EposSelector


def synthetic_values(periods=40, cells=64, slots=30, seed=0):
    """Traffic with a hotspot that drifts over the day, plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(periods)[:, None, None]
    n = np.arange(cells)[None, :, None]
    hot = (t // 4) % cells
    base = 2 + 20 * (n == hot) + 5 * ((n % 7) == 0)
    return rng.poisson(base * np.ones((1, 1, slots))).astype(np.int32)


CFG = ScenarioConfig(drones=6, periods=4, plans={"per_group": 16})


def test_pettingzoo_parallel_api():
    parallel_api_test(DroneSensingEnv(CFG, synthetic_values(), EposSelector.from_config(CFG.epos)), num_cycles=10)


def test_episode_walks_the_eval_split_and_truncates():
    V = synthetic_values()
    env = DroneSensingEnv(CFG, V, EposSelector.from_config(CFG.epos))
    obs, infos = env.reset(seed=1)
    start = infos["drone_0"]["period"]
    assert 32 <= start <= 36  # eval = last 20 % of 40 periods
    assert obs["drone_0"].shape == env.observation_space("drone_0").shape
    periods = []
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: 2 for a in env.agents})
        periods.append(infos["drone_0"]["period"])
    assert periods == list(range(start, start + CFG.periods))
    assert all(trunc.values()) and not env.agents
    for key in ("efficiency", "accuracy", "mismatch", "energy", "overall", "coverage", "battery_left"):
        assert key in infos["drone_3"]


def test_train_split_draws_from_the_first_80_percent():
    cfg = CFG.model_copy(update={"split": "train"})
    w = World(cfg, synthetic_values())
    starts = set()
    for s in range(30):
        w.reset(seed=s)
        starts.add(w.start)
    assert min(starts) >= 0 and max(starts) + cfg.periods <= 32
    assert len(starts) > 3


def test_step_executes_the_selected_plans_against_the_truth():
    V = synthetic_values()
    w = World(CFG, V, SequentialGreedySelector())
    w.reset(seed=2)
    period, v_hat = w.period, w.prediction.copy()
    acts = np.array([0, 1, 2, 3, 4, 5])
    book = w.plans(acts)  # the plans the step will choose from, one group per drone
    cands = [book.candidates(u, a) for u, a in enumerate(acts)]
    # the selector's own choice on the same candidates, with the period's EPOS seed
    picks = SequentialGreedySelector().select(cands, w.target.ravel().astype(float), seed=epos_seed(2, 0)).indices
    out = w.step(acts)
    assert np.array_equal(w.book.ones, book.ones) and np.array_equal(w.book.cost, book.cost)
    # every drone flew the chosen plan of the group of its direction; the aggregate is their sum
    expected = np.zeros(64 * 30, dtype=int)
    for u, (a, l) in enumerate(zip(acts, picks)):
        np.add.at(expected, cands[u].ones[l], 1)
        assert np.array_equal(out.visits[u], book.visits[book.index(u, a, l)])
    assert np.array_equal(out.aggregate.ravel(), expected)
    truth = V[period].astype(float)
    p = out.aggregate
    assert out.metrics.efficiency == pytest.approx((p * truth).sum() / truth.sum())
    eff_hat = (p * v_hat).sum() / v_hat.sum()
    acc_hat = 1 / np.sqrt(np.mean((p * v_hat - v_hat) ** 2))
    # the default credit: what the team's sensing gains from each drone's own plan, times U
    U = len(acts)
    for u in range(U):
        q = p.ravel().copy()
        np.subtract.at(q, cands[u].ones[picks[u]], 1)
        q = q.reshape(p.shape)
        without = (q * v_hat).sum() / v_hat.sum() + 1 / np.sqrt(np.mean((q * v_hat - v_hat) ** 2))
        assert out.rewards[u] == pytest.approx(U * (eff_hat + acc_hat - without) - out.energy[u])
    # the paper's literal reward: the team's Eff and Acc, each drone's own energy
    shared = World(CFG.model_copy(update={"reward": CFG.reward.model_copy(update={"credit": "shared"})}),
                   V, SequentialGreedySelector())
    shared.reset(seed=2)
    assert shared.step(acts).rewards == pytest.approx(eff_hat + acc_hat - out.energy)
    # drones land at their plans' destinations and leave from there next period
    assert list(w.stations) == list(out.dest)
    assert all(len(c) == 16 for c in cands)


def test_target_and_prediction_update_from_sensed_cells():
    w = World(CFG, synthetic_values(), SequentialGreedySelector())
    w.reset(seed=3)
    before = w.prediction.copy()
    out = w.step(np.zeros(CFG.drones, dtype=int))
    sensed = out.aggregate > 0
    unsensed_same = np.allclose(w.prediction[~sensed], before[~sensed])
    assert unsensed_same
    assert (w.target[~sensed] == 1).all()


def test_same_seed_same_episode_and_metrics():
    V = synthetic_values()
    a = run_episode(World(CFG, V, RandomSelector()), "random-directions", seed=5)
    b = run_episode(World(CFG, V, RandomSelector()), "random-directions", seed=5)
    c = run_episode(World(CFG, V, RandomSelector()), "random-directions", seed=6)
    assert a.mean_metrics() == b.mean_metrics()
    assert a.mean_metrics() != c.mean_metrics()


def test_greedy_flies_to_the_best_predicted_reachable_cell():
    V = synthetic_values()
    w = World(CFG, V)
    w.reset(seed=0)
    ex = greedy_execution(w)
    assert all(len(v) == 1 for v in ex.visits)
    assert (ex.cost <= 1 - CFG.plans.reserve + 1e-9).all()
    # drones at the same station choose the same cell: no coordination
    same = [u for u in range(CFG.drones) if w.stations[u] == w.stations[0]]
    assert len({int(ex.visits[u][0]) for u in same}) == 1
    res = run_episode(w, "greedy", seed=0)
    s = summarise([res])
    assert 0 < s["efficiency"]["mean"] and s["energy"]["mean"] <= 0.75


def test_greedy_spends_the_least_a_plan_may_and_the_original_rule_hovers_to_the_reserve():
    # GIVEN one episode start, under the calibrated budgets and under the original rule
    V = synthetic_values()
    calibrated = World(CFG, V)
    original = World(CFG.model_copy(update={"plans": CFG.plans.model_copy(update={"budget_floor": 0.0})}), V)
    for w in (calibrated, original):
        w.reset(seed=0)
    least, most = greedy_execution(calibrated), greedy_execution(original)
    minute = 60.0 * calibrated.power.hover_w / calibrated.power.battery_j
    # THEN Greedy spends the floor (airtime is whole minutes: at most one minute below it) ...
    floor = CFG.plans.budget_floor
    assert floor > 0 and ((least.cost > floor - minute) & (least.cost <= floor + 1e-9)).all()
    # ... the least any plan of the period may cost (plans draw from the floor up), while the
    # original rule hovers to the reserve
    book = calibrated.plans(np.zeros(CFG.drones, dtype=int))
    assert (book.cost > floor - minute).all() and book.cost.mean() > least.cost.mean() + 0.05
    assert (most.cost > 1 - CFG.plans.reserve - minute).all() and (most.cost > least.cost).all()
    # the same cell either way: only how long it is sensed changes
    assert [int(v[0]) for v in least.visits] == [int(v[0]) for v in most.visits]


def test_world_refuses_a_testbed_of_the_wrong_shape():
    with pytest.raises(WorldError, match="100 cells"):
        World(CFG, np.zeros((40, 100, 30)))
    with pytest.raises(WorldError, match="fewer than periods"):
        World(CFG.model_copy(update={"periods": 20}), synthetic_values())


def test_selectors_choose_from_each_agents_own_plans():
    w = World(CFG, synthetic_values())
    w.reset(seed=0)
    book = w.plans(np.ones(CFG.drones, dtype=int))
    cands = [book.candidates(u, 1) for u in range(CFG.drones)]
    res = SequentialGreedySelector().select(cands, np.ones(64 * 30), seed=0)
    assert len(res.indices) == CFG.drones
    assert all(0 <= i < len(c) for i, c in zip(res.indices, cands))
    assert aggregate(cands, res.indices).sum() == sum(len(c.ones[i]) for c, i in zip(cands, res.indices))
