"""The minute-by-minute world of the MAPPO baseline."""

import numpy as np
import pytest

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.timeslot import TimeslotWorld
from dorl_runtime.env.world import Execution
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


class _DroneByDrone:
    """The minute rules written out drone by drone, a slow reference for TimeslotWorld: a drone
    acts while it can still get home in time and within its usable battery, hovering senses its
    cell, a move takes the minute; at the period's end the trajectories fly through `World`."""

    def __init__(self, cfg, values):
        self.tw = TimeslotWorld(cfg, values)  # only for its World, grid and tables
        self.world = self.tw.world

    def reset(self, seed):
        self.world.reset(seed=seed)
        self._start()

    def _start(self):
        w = self.world
        self.minute = 0
        self.cell = [int(c) for c in w.grid.station_cells[w.stations]]
        self.flight = [0.0] * w.U
        self.active = [True] * w.U
        self.sensed = [[] for _ in range(w.U)]
        self.visits = [[c] for c in self.cell]
        self.period_obs = w.observations()

    def spent(self, flight_s, minutes):
        pm = self.world.power
        return pm.flight_w * flight_s + pm.hover_w * (60.0 * minutes - flight_s)

    def observations(self):
        w, tw = self.world, self.tw
        out = np.zeros((w.U, tw.obs_dim), dtype=np.float32)
        for u in range(w.U):
            out[u, : w.obs_dim] = self.period_obs[u]
            out[u, w.obs_dim + self.cell[u]] = 1.0
            out[u, -2] = self.minute / tw.S
            out[u, -1] = self.spent(self.flight[u], self.minute) / w.power.battery_j
        return out

    def step(self, actions):
        w, tw, pm, S = self.world, self.tw, self.world.power, self.tw.S
        for u in range(w.U):
            if not self.active[u]:
                continue
            c = self.cell[u]
            target = int(tw.neighbour[c, actions[u]])
            move = target != c
            flight = self.flight[u] + (w.grid.cell_distance[c, target] / pm.speed_mps if move else 0.0)
            back_min = int(tw.home_min[target])
            fits_time = self.minute + 1 + back_min <= S
            fits_energy = self.spent(flight + tw.home_m[target] / pm.speed_mps, self.minute + 1 + back_min) <= tw.usable_j + 1e-6
            if not (fits_time and fits_energy):
                self.active[u] = False  # heads home from where it is
                continue
            if move:
                self.visits[u].append(target)
            else:
                self.sensed[u].append(c * S + self.minute)
            self.cell[u], self.flight[u] = target, flight
        self.minute += 1
        if self.minute < S and any(self.active):
            return np.zeros(w.U), None
        cost, dest = [], []
        for u in range(w.U):
            c = self.cell[u]
            airtime = len(self.sensed[u]) + len(self.visits[u]) - 1 + int(tw.home_min[c])
            cost.append(self.spent(self.flight[u] + tw.home_m[c] / pm.speed_mps, airtime) / pm.battery_j)
            dest.append(int(w.grid.nearest_station[c]))
        out = w.execute(Execution(ones=tuple(np.array(s, dtype=np.int32) for s in self.sensed), cost=np.array(cost),
                                  dest=np.array(dest, dtype=np.int64), visits=tuple(np.array(v) for v in self.visits)))
        if not w.done:
            self._start()
        return out.rewards, out


@pytest.mark.parametrize("hover", [0.0, 0.6, 0.95])
@pytest.mark.parametrize("battery_j", [None, 2e6])
def test_every_minute_matches_the_drone_by_drone_reference(hover, battery_j):
    # GIVEN random episodes, from mostly moving to mostly hovering, on the shipped battery (it
    # ends the hovers) and on a big one (the period's end does: the way home must fit in time)
    cfg = ScenarioConfig(drones=6, periods=3, **({"energy": {"battery_j": battery_j}} if battery_j else {}))
    fast, ref = TimeslotWorld(cfg, synthetic_values()), _DroneByDrone(cfg, synthetic_values())
    for seed in range(3):
        rng = np.random.default_rng(seed)
        fast.reset(seed=seed)
        ref.reset(seed=seed)
        periods = 0
        while not fast.done:
            # THEN each minute's observation, reward and period outcome are the reference's, bit for bit
            assert np.array_equal(fast.observations(), ref.observations())
            acts = np.where(rng.random(cfg.drones) < hover, 0, rng.integers(0, 9, cfg.drones))
            (r1, o1), (r2, o2) = fast.step(acts), ref.step(acts)
            assert np.array_equal(r1, r2) and (o1 is None) == (o2 is None)
            if o1 is not None:
                periods += 1
                assert o1.metrics == o2.metrics and np.array_equal(o1.energy, o2.energy)
                assert np.array_equal(o1.aggregate, o2.aggregate) and np.array_equal(o1.dest, o2.dest)
                assert all(np.array_equal(a, b) for a, b in zip(o1.visits, o2.visits))
        assert ref.world.done and periods == cfg.periods
