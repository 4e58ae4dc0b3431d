"""Plan generation invariants (SPEC §2): range, time, reserve, cost, destination, determinism."""

import numpy as np
import pytest

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import N_ACTIONS, Grid
from dorl_runtime.env.plan_generation import PlanGenerationError, PlanGenerator


@pytest.fixture(scope="module", params=[4, 9])
def setup(request):
    cfg = ScenarioConfig(drones=9, stations=request.param, plans={"per_group": 32})
    gen = PlanGenerator(cfg)
    stations = np.arange(cfg.drones) % cfg.stations
    book = gen.generate(stations, np.random.default_rng(7))
    return cfg, gen, book


def test_grid_stations_and_ranges():
    g = Grid(8, 8, 200.0, 4)
    assert list(g.station_cells) == [18, 22, 50, 54]
    assert list(g.strip_width) == [400.0] * 4
    # north of station 18 (row 2, col 2): rows 0-1, columns 1-3
    assert sorted(g.search_range(0, 1)) == [1, 2, 3, 9, 10, 11]
    g9 = Grid(8, 8, 200.0, 9)
    assert len(set(g9.station_cells)) == 9


def test_every_plan_visits_its_search_range(setup):
    cfg, gen, book = setup
    for u in range(book.drones):
        for a in range(N_ACTIONS):
            K = set(gen.grid.search_range(int(book.origin[book.index(u, a, 0)]), a).tolist())
            for l in range(book.per_group):
                p = book.index(u, a, l)
                assert set(book.visits[p].tolist()) <= K
                cells = set((book.plan_ones(p) // cfg.timeslots).tolist())
                assert cells == set(book.visits[p].tolist())


def test_timeline_fits_period_and_reserve(setup):
    cfg, gen, book = setup
    assert book.airtime_min.max() <= cfg.timeslots
    assert book.cost.max() <= 1 - cfg.plans.reserve + 1e-12
    assert (book.sense_min >= 1).all()
    for p in range(0, book.total, 17):
        ones = book.plan_ones(p)
        slots = ones % cfg.timeslots
        assert len(np.unique(slots)) == len(slots), "a drone senses one cell per minute"
        assert len(ones) == book.sense_min[p].sum()


def test_cost_is_the_routes_energy(setup):
    cfg, gen, book = setup
    pm = PowerModel.from_config(cfg.energy)
    g = gen.grid
    for p in range(0, book.total, 13):
        route = [g.station_cells[book.origin[p]], *book.visits[p], g.station_cells[book.dest[p]]]
        dist = sum(g.cell_distance[a, b] for a, b in zip(route, route[1:]))
        t_f = dist / pm.speed_mps
        assert book.flight_s[p] == pytest.approx(t_f)
        hover = 60 * book.airtime_min[p] - t_f
        assert book.cost[p] == pytest.approx((pm.flight_w * t_f + pm.hover_w * hover) / pm.battery_j)


def test_shortest_order_and_nearest_destination(setup):
    cfg, gen, book = setup
    g = gen.grid
    for p in range(0, book.total, 11):
        a, b = book.visits[p]
        start = g.station_cells[book.origin[p]]

        def length(x, y):
            return g.cell_distance[start, x] + g.cell_distance[x, y] + g.station_to_cell[g.nearest_station[y], y]

        assert length(a, b) <= length(b, a) + 1e-9
        assert book.dest[p] == g.nearest_station[b]


def test_sensing_follows_the_route_in_time(setup):
    cfg, gen, book = setup
    S = cfg.timeslots
    for p in range(0, book.total, 7):
        ones = book.plan_ones(p)
        first = ones[ones // S == book.visits[p][0]] % S
        second = ones[ones // S == book.visits[p][1]] % S
        if book.visits[p][0] != book.visits[p][1]:
            assert first.max() < second.min()


def test_group_plans_differ_in_cost(setup):
    _, _, book = setup
    c = book.candidates(0, 0)
    assert len(c) == book.per_group
    assert np.unique(np.round(c.costs, 6)).size > book.per_group // 2


def test_deterministic_per_seed():
    cfg = ScenarioConfig(drones=5)
    gen = PlanGenerator(cfg)
    st = np.array([0, 1, 2, 3, 0])
    a = gen.generate(st, np.random.default_rng(3))
    b = gen.generate(st, np.random.default_rng(3))
    c = gen.generate(st, np.random.default_rng(4))
    assert np.array_equal(a.ones, b.ones) and np.array_equal(a.cost, b.cost)
    assert not np.array_equal(a.cost, c.cost)


def test_matrix_is_sparse_and_binary(setup):
    cfg, _, book = setup
    m = book.matrix(book.index(1, 3, 2))
    assert m.shape == (cfg.grid.cells, cfg.timeslots)
    assert set(np.unique(m)) <= {0, 1}
    assert m.sum() <= cfg.timeslots


def test_impossible_scenario_is_refused_clearly():
    cfg = ScenarioConfig(grid={"rows": 8, "cols": 8, "cell_m": 1500.0}, stations=4, drones=2)
    with pytest.raises(PlanGenerationError, match="no feasible plan|battery"):
        PlanGenerator(cfg).generate(np.array([0, 1]), np.random.default_rng(0))


def test_random_destinations_for_the_epos_baseline():
    cfg = ScenarioConfig(drones=4, plans={"per_group": 32})
    gen = PlanGenerator(cfg)
    book = gen.generate(np.arange(4), np.random.default_rng(1), random_destinations=True)
    g = gen.grid
    assert set(book.dest.tolist()) == {0, 1, 2, 3}
    assert (book.dest != g.nearest_station[book.visits[:, -1]]).any()
    pm = PowerModel.from_config(cfg.energy)
    for p in range(0, book.total, 29):
        route = [g.station_cells[book.origin[p]], *book.visits[p], g.station_cells[book.dest[p]]]
        dist = sum(g.cell_distance[a, b] for a, b in zip(route, route[1:]))
        assert book.flight_s[p] == pytest.approx(dist / pm.speed_mps)
    assert book.airtime_min.max() <= cfg.timeslots


def test_a_budget_floor_raises_every_plan_to_it_and_changes_nothing_else():
    # GIVEN the same drones and seed with the original rule and with budgets from 60 % up
    base = ScenarioConfig(drones=9, plans={"per_group": 32, "budget_floor": 0.0})
    floored = ScenarioConfig(drones=9, plans={"per_group": 32, "budget_floor": 0.6})
    stations = np.arange(9) % base.stations
    a = PlanGenerator(base).generate(stations, np.random.default_rng(7))
    b = PlanGenerator(floored).generate(stations, np.random.default_rng(7))
    # THEN the routes are the same, every floored plan spends at least the floor (a whole
    # minute below it at most: airtime is counted in minutes) and never more than the cap
    assert np.array_equal(a.visits, b.visits) and np.array_equal(a.dest, b.dest)
    pm = PowerModel.from_config(base.energy)
    minute = 60.0 * pm.hover_w / pm.battery_j
    assert (b.cost >= 0.6 - minute).all() and (b.cost <= 1 - base.plans.reserve + 1e-12).all()
    assert (b.cost >= a.cost - 1e-12).all() and b.cost.mean() > a.cost.mean()


def test_a_budget_floor_above_the_cap_is_refused():
    with pytest.raises(ValueError, match="budget_floor=0.8 is above 1 − plans.reserve"):
        ScenarioConfig(plans={"budget_floor": 0.8})
