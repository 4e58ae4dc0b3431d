"""What the baselines that need no learning do in the world (SPEC §4): Greedy's plans and the
EPOS baseline's random directions (their evaluations: `methods.greedy`, `methods.epos_baseline`)."""

from __future__ import annotations

import numpy as np

from dorl_runtime.env.grid import N_ACTIONS
from dorl_runtime.env.world import Execution, World


def greedy_execution(world: World) -> Execution:
    """Greedy: each drone alone flies to the one cell of highest predicted value it can reach,
    hovers there as long as the battery (less the reserve) and the period allow, and returns to
    the station nearest that cell. No coordination: drones at one station pick the same cell.

    The value of a cell is V̂ summed over the minutes the drone would sense it; ties go to the
    lower cell index.
    """
    g, pm, S = world.grid, world.power, world.S
    usable = (1.0 - world.cfg.plans.reserve) * pm.battery_j
    home = g.station_to_cell[g.nearest_station, np.arange(g.cells)]  # (N,) cell -> nearest station
    v_hat = world.prediction
    csum = np.concatenate([np.zeros((g.cells, 1)), np.cumsum(v_hat, axis=1)], axis=1)
    ones, cost, dest, visits = [], [], [], []
    plan_cache: dict[int, tuple[np.ndarray, float, int, np.ndarray]] = {}
    for station in world.stations:
        station = int(station)
        if station not in plan_cache:
            out_m = g.station_to_cell[station]
            flight_s = (out_m + home) / pm.speed_mps
            leg0 = np.ceil(out_m / pm.speed_mps / 60.0 - 1e-9).astype(np.int64)
            leg1 = np.ceil(home / pm.speed_mps / 60.0 - 1e-9).astype(np.int64)
            air = np.floor((usable - pm.flight_w * flight_s + pm.hover_w * flight_s) / (60.0 * pm.hover_w) + 1e-9)
            air = np.minimum(air.astype(np.int64), S)
            hover = air - leg0 - leg1
            end = np.clip(leg0 + np.maximum(hover, 0), 0, S)
            value = csum[np.arange(g.cells), end] - csum[np.arange(g.cells), np.minimum(leg0, S)]
            value = np.where(hover >= 1, value, -np.inf)
            n = int(np.argmax(value))
            idx = (n * S + np.arange(leg0[n], leg0[n] + hover[n])).astype(np.int32)
            joules = pm.flight_w * flight_s[n] + pm.hover_w * (60.0 * air[n] - flight_s[n])
            plan_cache[station] = (idx, joules / pm.battery_j, int(g.nearest_station[n]), np.array([n]))
        i, c, d, v = plan_cache[station]
        ones.append(i)
        cost.append(c)
        dest.append(d)
        visits.append(v)
    return Execution(tuple(ones), np.array(cost), np.array(dest, dtype=np.int64), tuple(visits))


def random_directions(world: World, rng: np.random.Generator) -> np.ndarray:
    """One uniformly random direction per drone (the EPOS baseline's long-term 'strategy')."""
    return rng.integers(0, N_ACTIONS, size=world.U)
