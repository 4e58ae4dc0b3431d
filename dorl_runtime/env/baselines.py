"""What the baselines that need no learning do in the world (SPEC §4): Greedy's plans and the
EPOS baseline's random directions (their evaluations: `methods.greedy`, `methods.epos_baseline`).

Both are per drone: `greedy_plan` needs only the drone's station and its V̂, `random_directions`
only the drone's id, the episode seed and the period index, so a drone process computes its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dorl_runtime.env.energy import PowerModel
from dorl_runtime.env.grid import Grid
from dorl_runtime.env.streams import random_direction
from dorl_runtime.env.world import Execution, World


@dataclass(frozen=True)
class GreedyPlan:
    """The one plan Greedy flies from a station."""

    ones: np.ndarray  # int32, flat n·S + s indices sensed
    cost: float  # battery fraction
    dest: int  # landing station
    visits: np.ndarray  # int64, (1,): the cell hovered over


def greedy_plan(
    grid: Grid, power: PowerModel, slots: int, reserve: float, v_hat: np.ndarray, station: int,
    budget_floor: float,
) -> GreedyPlan:
    """Greedy from `station`: fly to the one cell of highest predicted value it can reach, sense
    it, and land at the station nearest that cell.

    How long it senses follows the plans' budget rule (`plans.budget_floor`): with a floor, the
    least budget any plan may draw (that fraction of the battery, or the trip to the cell and one
    sensing minute where that is more), so that Greedy, one cell and least travel, spends the
    least energy of all methods, as in the paper (§6.2); with no floor (the original rule) as
    long as the battery less `reserve` and the period allow.

    The value of a cell is V̂ (cells × slots) summed over the minutes the drone would sense it;
    ties go to the lower cell index.
    """
    g, pm, S = grid, power, slots
    cells = np.arange(g.cells)
    home = g.station_to_cell[g.nearest_station, cells]  # (N,) cell -> its nearest station
    csum = np.concatenate([np.zeros((g.cells, 1)), np.cumsum(v_hat, axis=1)], axis=1)
    out_m = g.station_to_cell[int(station)]
    flight_s = (out_m + home) / pm.speed_mps
    leg0 = np.ceil(out_m / pm.speed_mps / 60.0 - 1e-9).astype(np.int64)
    leg1 = np.ceil(home / pm.speed_mps / 60.0 - 1e-9).astype(np.int64)

    def joules(air_min, fly_s):
        return pm.flight_w * fly_s + pm.hover_w * (60.0 * air_min - fly_s)

    usable = np.full(g.cells, (1.0 - reserve) * pm.battery_j)
    if budget_floor > 0:
        usable = np.minimum(usable, np.maximum(budget_floor * pm.battery_j, joules(leg0 + leg1 + 1, flight_s)))
    air = np.floor((usable - pm.flight_w * flight_s + pm.hover_w * flight_s) / (60.0 * pm.hover_w) + 1e-9)
    air = np.minimum(air.astype(np.int64), S)
    hover = air - leg0 - leg1
    end = np.clip(leg0 + np.maximum(hover, 0), 0, S)
    value = csum[cells, end] - csum[cells, np.minimum(leg0, S)]
    value = np.where(hover >= 1, value, -np.inf)
    n = int(np.argmax(value))
    ones = (n * S + np.arange(leg0[n], leg0[n] + hover[n])).astype(np.int32)
    cost = joules(air[n], flight_s[n]) / pm.battery_j
    return GreedyPlan(ones, float(cost), int(g.nearest_station[n]), np.array([n]))


def greedy_execution(world: World) -> Execution:
    """Greedy for every drone of the world (`greedy_plan` with the world's V̂). No
    coordination: drones at one station fly the same plan."""
    plans: dict[int, GreedyPlan] = {}
    for station in world.stations:
        station = int(station)
        if station not in plans:
            plans[station] = greedy_plan(
                world.grid, world.power, world.S, world.cfg.plans.reserve, world.prediction, station,
                world.cfg.plans.budget_floor,
            )
    rows = [plans[int(m)] for m in world.stations]
    return Execution(
        tuple(p.ones for p in rows),
        np.array([p.cost for p in rows]),
        np.array([p.dest for p in rows], dtype=np.int64),
        tuple(p.visits for p in rows),
    )


def random_directions(world: World, seed: int, t: int) -> np.ndarray:
    """One uniformly random direction per drone (the EPOS baseline's long-term 'strategy') for
    period index t of the episode seeded `seed`: drone u's from its own stream."""
    return np.array([random_direction(seed, u, t) for u in range(world.U)], dtype=np.int64)
