"""Per-drone random streams: a drone alone reproduces exactly what the in-process world and the
learner compute for it — its plans, its direction, its Greedy plan, its policy row and its
sampled action — from its id, the episode seed and the period index."""

import numpy as np
import pytest
import torch

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.policy.numpy_policy import NumpyPolicy, sample_actions, softmax
from dorl_runtime.coordinator.policy import RecurrentActor, export_policy
from dorl_runtime.coordinator.rollout import collect
from dorl_runtime.env.baselines import greedy_execution, greedy_plan, random_directions
from dorl_runtime.env.episodes import run_episode
from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.plan_generation import PlanBook, PlanGenerator
from dorl_runtime.env.streams import (
    PLANS,
    action_uniform,
    action_uniforms,
    drone_stream,
    epos_seed,
    random_direction,
)
from dorl_runtime.env.vecenv import WorldVecEnv
from dorl_runtime.env.world import World
from dorl_runtime.epos.selector import EposSelector
from dorl_runtime.methods.selectors import NamedSelector
from tests.test_env import synthetic_values

U = 5
ACTS = np.array([0, 2, 4, 6, 8])
SMALL = ScenarioConfig(drones=U, periods=3, grid={"rows": 4, "cols": 4}, timeslots=10, plans={"per_group": 8})
# 500 m cells and 8-minute periods: many random cell pairs do not fit, so plans are redrawn
TIGHT = ScenarioConfig(drones=U, timeslots=8, grid={"rows": 8, "cols": 8, "cell_m": 500.0}, stations=4,
                       plans={"per_group": 16})


def _plan(book: PlanBook, p: int) -> tuple:
    return (book.plan_ones(p).tolist(), book.cost[p], book.origin[p], book.dest[p], book.visits[p].tolist(),
            book.sense_min[p].tolist(), book.flight_s[p], book.airtime_min[p])


def _assert_rows_are_each_drone_alone(gen: PlanGenerator, stations, seed, t, actions, random_destinations):
    rngs = [drone_stream(seed, u, t, PLANS) for u in range(len(stations))]
    book = gen.generate(stations, rngs, random_destinations, actions=actions)
    groups = [None] * len(stations) if actions is None else [[a] for a in actions]
    per_drone = book.total // len(stations)
    for u in range(len(stations)):
        alone = gen.generate(stations[u : u + 1], [drone_stream(seed, u, t, PLANS)], random_destinations,
                             actions=groups[u])
        assert alone.total == per_drone
        for p in range(per_drone):
            assert _plan(book, u * per_drone + p) == _plan(alone, p), f"drone {u}, plan {p}"
    return rngs


def _redrawn(gen: PlanGenerator, rngs, seed, t, plans_per_drone) -> list[bool]:
    """Which drones drew more numbers than one pass (|J| cells + a budget per plan) takes."""
    out = []
    for u, used in enumerate(rngs):
        once = drone_stream(seed, u, t, PLANS)
        once.random(plans_per_drone * (gen.J + 1))
        out.append(once.bit_generator.state != used.bit_generator.state)
    return out


# -- (a) plan generation, drone by drone ---------------------------------------------------------


@pytest.mark.parametrize("random_destinations", [False, True])
def test_each_drone_generates_its_own_rows_of_the_book(random_destinations):
    gen = PlanGenerator(ScenarioConfig(drones=U, plans={"per_group": 16}))
    stations = np.array([0, 1, 2, 3, 0])
    _assert_rows_are_each_drone_alone(gen, stations, 11, 2, ACTS, random_destinations)
    _assert_rows_are_each_drone_alone(gen, stations, 11, 2, None, random_destinations)  # all nine groups


def test_each_drone_generates_its_own_rows_when_plans_are_redrawn():
    gen = PlanGenerator(TIGHT)
    stations = np.arange(U) % TIGHT.stations
    rngs = _assert_rows_are_each_drone_alone(gen, stations, 3, 0, ACTS, False)
    redrawn = _redrawn(gen, rngs, 3, 0, TIGHT.plans.per_group)
    # GIVEN a map where some drones redraw infeasible plans and others do not
    assert any(redrawn) and not all(redrawn), redrawn
    # THEN every plan still fits the period
    book = gen.generate(stations, [drone_stream(3, u, 0, PLANS) for u in range(U)], actions=ACTS)
    assert book.airtime_min.max() <= TIGHT.timeslots


def test_a_book_of_chosen_groups_refuses_other_groups():
    gen = PlanGenerator(SMALL)
    book = gen.period_plans(1, 0, np.arange(U) % SMALL.stations, ACTS)
    L = SMALL.plans.per_group
    assert book.total == U * L and list(book.actions) == list(ACTS)
    assert book.index(3, 6, 2) == 3 * L + 2
    assert len(book.candidates(4, 8)) == L
    with pytest.raises(ValueError, match="drone 1 has plans for direction 2 only, not for direction 3"):
        book.candidates(1, 3)
    with pytest.raises(ValueError, match="drone 7 is not in this book"):
        book.index(7, 0, 0)
    with pytest.raises(ValueError, match="one direction in 0..8 per drone"):
        gen.period_plans(1, 0, np.arange(U) % SMALL.stations, [0, 1])


# -- (b) the world: each drone's plans alone + the selector -------------------------------------


@pytest.mark.parametrize("random_destinations", [False, True])
def test_world_step_is_each_drones_plans_and_the_seeded_selector(random_destinations):
    values = synthetic_values(40, 16, 10)
    selector = EposSelector.from_config(SMALL.epos)
    w = World(SMALL, values, EposSelector.from_config(SMALL.epos), random_destinations=random_destinations)
    seed = 17
    w.reset(seed=seed)
    while not w.done:
        t, acts = w.t, random_directions(w, seed, w.t)
        # WHEN each drone generates its plans by itself, knowing only its id, station, seed and t
        alone = [w.generator.period_plans(seed, t, w.stations[u : u + 1], acts[u : u + 1], drones=[u],
                                          random_destinations=random_destinations) for u in range(U)]
        cands = [b.candidates(0, int(a)) for b, a in zip(alone, acts)]
        picks = selector.select(cands, w.target.ravel().astype(float), seed=epos_seed(seed, t)).indices
        out = w.step(acts)
        # THEN the world flew exactly the plans they would have chosen
        expected = np.zeros(w.N * w.S, dtype=np.int64)
        for u, (b, l) in enumerate(zip(alone, picks)):
            np.add.at(expected, b.plan_ones(int(l)), 1)
            assert np.array_equal(out.visits[u], b.visits[l])
            assert out.energy[u] == b.cost[l] and out.dest[u] == b.dest[l]
        assert np.array_equal(out.aggregate.ravel(), expected)


def test_asking_for_the_plans_changes_nothing():
    values = synthetic_values(40, 16, 10)
    a, b = (World(SMALL, values, EposSelector.from_config(SMALL.epos)) for _ in range(2))
    a.reset(seed=4)
    b.reset(seed=4)
    a.plans(ACTS)
    a.plans((ACTS + 1) % N_ACTIONS)
    assert np.array_equal(a.step(ACTS).aggregate, b.step(ACTS).aggregate)


# -- (c) Greedy, drone by drone ------------------------------------------------------------------


def test_greedy_plan_is_greedy_execution_row_by_row():
    values = synthetic_values()
    cfg = ScenarioConfig(drones=6, periods=4, plans={"per_group": 16})
    w = World(cfg, values)
    w.reset(seed=0)
    for _ in range(3):  # later periods: drones spread over the stations, V̂ has moved
        ex = greedy_execution(w)
        for u in range(cfg.drones):
            g = greedy_plan(w.grid, w.power, w.S, cfg.plans.reserve, w.prediction, int(w.stations[u]), cfg.plans.budget_floor)
            assert np.array_equal(g.ones, ex.ones[u]) and g.ones.dtype == np.int32
            assert g.cost == ex.cost[u] and g.dest == ex.dest[u] and np.array_equal(g.visits, ex.visits[u])
        w.execute(ex)


# -- (d) determinism -----------------------------------------------------------------------------


def test_same_seed_same_episode_and_different_seeds_differ():
    values = synthetic_values(40, 16, 10)

    def episode(seed):
        w = World(SMALL, values, EposSelector.from_config(SMALL.epos), random_destinations=True)
        return run_episode(w, "random-directions", seed=seed).outcomes

    a, b, c = episode(5), episode(5), episode(6)
    assert all(np.array_equal(x.aggregate, y.aggregate) and np.array_equal(x.actions, y.actions)
               and np.array_equal(x.dest, y.dest) for x, y in zip(a, b))
    assert any(not np.array_equal(x.aggregate, y.aggregate) for x, y in zip(a, c))


def test_streams_are_stateless_and_keyed_by_every_part():
    base = drone_stream(7, 2, 3, PLANS).random(4)
    assert np.array_equal(base, drone_stream(7, 2, 3, PLANS).random(4))  # a restarted drone
    for other in [(8, 2, 3, PLANS), (7, 1, 3, PLANS), (7, 2, 4, PLANS), (7, 2, 3, PLANS + 1)]:
        assert not np.array_equal(base, drone_stream(*other).random(4)), other
    seeds = [epos_seed(s, t) for s in range(20) for t in range(10)]
    assert all(0 <= s < 2**31 for s in seeds) and len(set(seeds)) == len(seeds)
    dirs = [random_direction(s, u, 0) for s in range(40) for u in range(5)]
    assert set(dirs) == set(range(N_ACTIONS))


def test_batched_action_uniforms_are_each_drones_own():
    seeds = [0, 1, 5, 2**31 - 1, 2**32 - 1, 2**32, 2**40 + 7, 2**64 + 3, 12345678901234567890123]
    for t in (0, 1, 239, 2**33 + 1):
        batch = action_uniforms(seeds, 17, t)
        assert batch.shape == (len(seeds), 17)
        assert np.array_equal(batch, [[action_uniform(s, u, t) for u in range(17)] for s in seeds]), t


# -- the policy: a drone's own row is its row of the batch ---------------------------------------


def _shifted(a: np.ndarray, offset: int) -> np.ndarray:
    """A float64 copy of `a` starting `offset` bytes past a 64-byte boundary."""
    buf = np.empty(a.size * 8 + 128, dtype=np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    out = buf[start : start + a.size * 8].view(np.float64).reshape(a.shape)
    out[...] = a
    return out


def _random_policy(rng, feature_norm: bool, agent_ids: int, offset: int = 0) -> NumpyPolicy:
    D, H, A, layers = 23, 13, N_ACTIONS, 2  # odd sizes: numpy's SIMD loops run their tails
    shapes = {"head.weight": (A, H), "head.bias": (A,)}
    if feature_norm:
        shapes |= {"norm.weight": (D + agent_ids,), "norm.bias": (D + agent_ids,)}
    for k in range(layers):
        inp = D + agent_ids if k == 0 else H
        shapes |= {f"gru.weight_ih_l{k}": (3 * H, inp), f"gru.weight_hh_l{k}": (3 * H, H),
                   f"gru.bias_ih_l{k}": (3 * H,), f"gru.bias_hh_l{k}": (3 * H,)}
    arrays = {k: _shifted(rng.standard_normal(s), offset) for k, s in shapes.items()}
    meta = {"obs_dim": D, "n_actions": A, "hidden": H, "layers": layers, "feature_norm": feature_norm,
            "agent_ids": agent_ids}
    return NumpyPolicy(arrays, meta)


@pytest.mark.parametrize("feature_norm,agent_ids", [(True, 8), (False, 0)])
def test_policy_rows_do_not_depend_on_the_batch(feature_norm, agent_ids):
    B = 37
    rng = np.random.default_rng(0)
    policy = _random_policy(np.random.default_rng(1), feature_norm, agent_ids)
    # the drone's copy of the policy file lies elsewhere in memory than the learner's
    drone_copy = _random_policy(np.random.default_rng(1), feature_norm, agent_ids, offset=8)
    obs = rng.standard_normal((B, policy.obs_dim)) * 3
    state = rng.standard_normal(policy.initial_state(B).shape)
    ids = rng.integers(0, agent_ids, B) if agent_ids else None
    logits, new = policy.forward(obs, state, ids)
    probs = softmax(logits)
    uniforms = rng.random(B)
    actions = sample_actions(probs, uniforms)
    for i in range(B):
        own_ids = None if ids is None else ids[i : i + 1]
        for p, off in ((policy, 0), (drone_copy, 24)):
            row, row_state = p.forward(_shifted(obs[i : i + 1], off), _shifted(state[:, i : i + 1], off), own_ids)
            assert np.array_equal(row, logits[i : i + 1]), f"row {i}: logits differ by {np.abs(row - logits[i]).max()}"
            assert np.array_equal(row_state, new[:, i : i + 1]), f"row {i}: state differs"
            a, pr, _ = p.act(obs[i : i + 1], state[:, i : i + 1], ids=own_ids, uniforms=uniforms[i : i + 1])
            assert np.array_equal(pr, probs[i : i + 1]) and a[0] == actions[i]


# -- the learner's rollout samples what each drone samples ---------------------------------------


def test_rollout_actions_are_what_each_drone_samples_by_itself():
    cfg = ScenarioConfig(drones=4, periods=3, grid={"rows": 4, "cols": 4}, timeslots=10, plans={"per_group": 8})
    env = WorldVecEnv(cfg, synthetic_values(40, 16, 10), 2, NamedSelector.of("random"))
    torch.manual_seed(0)
    actor = RecurrentActor(env.obs_dim, N_ACTIONS, 16, 2, True, agent_ids=cfg.drones, head_gain=2.0)
    seeds = [101, 202]
    ro = collect(env, actor, None, seeds, sample=True)
    greedy = collect(env, actor, None, seeds, sample=False)
    policy = export_policy(actor)
    with torch.no_grad():
        logp_all = torch.log_softmax(actor(torch.from_numpy(ro.obs), actor.initial_state(8))[0], -1).numpy()
    for e, seed in enumerate(seeds):
        for u in range(cfg.drones):
            state = policy.initial_state(1)
            for t in range(cfg.periods):
                # a drone: its own observation row, its own state, its own uniform
                a, probs, state = policy.act(ro.obs[t, e, u][None], state, ids=np.array([u]),
                                             uniforms=np.array([action_uniform(seed, u, t)]))
                assert a[0] == ro.actions[t, e, u], (e, u, t)
                assert ro.logp[t, e, u] == pytest.approx(logp_all[t, e, u, a[0]], abs=1e-6)  # the torch actor's
    assert len(np.unique(ro.actions)) > 3  # really sampled, not the most likely action throughout
    assert not np.array_equal(ro.actions, greedy.actions)
    env.close()
