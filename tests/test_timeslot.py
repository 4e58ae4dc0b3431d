"""The minute-by-minute world of the MAPPO baseline."""

import numpy as np
import pytest

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.timeslot import TimeslotWorld
from test_env import synthetic_values

CFG = ScenarioConfig(drones=5, periods=2)


def run_period(tw, policy):
    rewards, out, steps = None, None, 0
    while out is None:
        rewards, out = tw.step(policy(tw))
        steps += 1
        if out is None:
            assert not rewards.any(), "rewards come only at the period's end"
    return rewards, out, steps


def test_random_minutes_respect_battery_period_and_grid():
    tw = TimeslotWorld(CFG, synthetic_values())
    tw.reset(seed=1)
    rng = np.random.default_rng(0)
    start_cells = tw.world.grid.station_cells[tw.world.stations].copy()
    rewards, out, steps = run_period(tw, lambda t: rng.integers(0, 9, CFG.drones))
    assert steps <= CFG.timeslots
    assert (out.energy <= 1 - CFG.plans.reserve + 1e-9).all()
    g = tw.world.grid
    for u, visits in enumerate(out.visits):
        assert visits[0] == start_cells[u]
        for a, b in zip(visits, visits[1:]):
            assert g.cell_distance[a, b] <= np.sqrt(2) * g.cell_m + 1e-6, "moves go to neighbours only"
        assert out.dest[u] == g.nearest_station[visits[-1]]
    assert rewards == pytest.approx(out.rewards)


def test_hovering_senses_the_current_cell_each_minute():
    tw = TimeslotWorld(CFG, synthetic_values())
    tw.reset(seed=2)
    cells = tw.world.grid.station_cells[tw.world.stations].copy()
    _, out, steps = run_period(tw, lambda t: np.zeros(CFG.drones, dtype=int))
    S = CFG.timeslots
    for u in range(CFG.drones):
        sensed = np.flatnonzero(out.aggregate[cells[u]] > 0)
        assert list(sensed) == list(range(len(sensed)))  # from minute 0 on, contiguous
    # at the station cell the trip home is free, so the battery reserve ends the hover
    assert out.energy == pytest.approx(np.full(CFG.drones, out.energy[0]))
    assert out.energy[0] <= 0.75 and steps < S


def test_moving_off_the_map_is_a_hover():
    tw = TimeslotWorld(ScenarioConfig(drones=1, periods=1, stations=1, grid={"rows": 2, "cols": 2}), np.ones((10, 4, 30), dtype=int))
    assert tw.neighbour[0, 1] == 0 and tw.neighbour[0, 4] == 0  # north-west corner: N and W stay
    assert tw.neighbour[0, 2] == 1 and tw.neighbour[0, 3] == 2 and tw.neighbour[0, 6] == 3


def test_same_seed_same_trajectories():
    def episode():
        tw = TimeslotWorld(CFG, synthetic_values())
        tw.reset(seed=4)
        rng = np.random.default_rng(9)
        outs = []
        while not tw.done:
            _, out = tw.step(rng.integers(0, 9, CFG.drones))
            if out is not None:
                outs.append(out.metrics.overall)
        return outs

    assert episode() == episode()
