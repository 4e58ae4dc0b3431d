"""The minute-by-minute world of the MAPPO baseline (§6.2, SPEC §4).

Each minute every drone either hovers and senses its current cell (action 0) or moves to one of
the eight neighbouring cells (1 N, 2 E, 3 S, 4 W, 5 NE, 6 SE, 7 SW, 8 NW — the same compass as
DO-RL's directions); a move off the map is a hover. A move takes one minute of the timeline
(flying d/v seconds, hovering the rest of the minute) and senses nothing. A drone keeps acting
while it can still get home in time and within its battery less the reserve; then it returns to
the station nearest its cell, and at the end of the period the trajectories are flown as plans
through the period-level `World`, so prediction, target, metrics and the reward r_u = Eff + Acc −
E_u (given at the period's last minute) are exactly those of DO-RL.
"""

from __future__ import annotations

import numpy as np

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.env.grid import DIRECTIONS, N_ACTIONS
from dorl_runtime.env.world import Execution, PeriodOutcome, World


class TimeslotWorld:
    def __init__(self, cfg: ScenarioConfig, values: np.ndarray) -> None:
        # no plan book: the trajectories are flown as plans through execute(); the world's
        # generator draws after the episode's start, so skipping them changes nothing here
        self.world = World(cfg, values, selector=None, generate_plans=False)
        g = self.world.grid
        self.U, self.N, self.S = self.world.U, self.world.N, self.world.S
        pm = self.world.power
        self.usable_j = (1.0 - cfg.plans.reserve) * pm.battery_j
        # neighbour[n, a]: the cell a move in direction a leads to (itself for a = 0 or off-map)
        r, c = np.divmod(np.arange(self.N), g.cols)
        step = np.rint(DIRECTIONS * np.sqrt(2)).clip(-1, 1).astype(int)  # diagonals → ±1, ±1
        nr, nc = r[:, None] + step[None, :, 1], c[:, None] + step[None, :, 0]
        inside = (nr >= 0) & (nr < g.rows) & (nc >= 0) & (nc < g.cols)
        self.neighbour = np.where(inside, nr * g.cols + nc, np.arange(self.N)[:, None])
        self.home_m = g.station_to_cell[g.nearest_station, np.arange(self.N)]
        self.home_min = np.ceil(self.home_m / pm.speed_mps / 60.0 - 1e-9).astype(np.int64)
        # per-minute lookups, precomputed (the same divisions, so the same values)
        self.leg_s = g.cell_distance / pm.speed_mps  # seconds to fly from cell a to cell b
        self.home_s = self.home_m / pm.speed_mps  # seconds from a cell back to its station
        self._u = np.arange(self.U)
        self._zero_rewards = np.zeros(self.U)

    @property
    def obs_dim(self) -> int:
        return self.world.obs_dim + self.N + 2

    @property
    def done(self) -> bool:
        return self.world.done

    def reset(self, seed: int | None = None, start: int | None = None) -> None:
        self.world.reset(seed=seed, start=start)
        self._start_period()

    def _start_period(self) -> None:
        w = self.world
        self.minute = 0
        self.cell = w.grid.station_cells[w.stations].copy()
        self.start_cell = self.cell.copy()
        self.flight_s = np.zeros(self.U)
        self.active = np.ones(self.U, dtype=bool)
        # per minute: which drones sensed and which moved (and the cell they sensed or moved to);
        # the period's sensed indices and visited cells are read from these at its end
        self._sensed_log: list[np.ndarray] = []
        self._moved_log: list[np.ndarray] = []
        self._cell_log: list[np.ndarray] = []
        self.period_obs = w.observations()
        # the observation's constant part: DO-RL's period observation, then the cell one-hot
        self._obs = np.zeros((self.U, self.obs_dim), dtype=np.float32)
        self._obs[:, : w.obs_dim] = self.period_obs

    def _spent_j(self, flight_s: np.ndarray, minutes: np.ndarray | int) -> np.ndarray:
        pm = self.world.power
        return pm.flight_w * flight_s + pm.hover_w * (60.0 * minutes - flight_s)

    def observations(self) -> np.ndarray:
        """Period observation of DO-RL + current cell one-hot + minute/S + energy spent."""
        obs = self._obs.copy()
        D0 = self.world.obs_dim
        obs[self._u, D0 + self.cell] = 1.0
        obs[:, -2] = np.float32(self.minute / self.S)
        obs[:, -1] = (self._spent_j(self.flight_s, self.minute) / self.world.power.battery_j).astype(np.float32)
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, PeriodOutcome | None]:
        """One minute. Returns rewards (U,) — non-zero only at a period's end — and the
        period's outcome when the period ended."""
        acts = np.asarray(actions, dtype=np.int64)
        if acts.shape != (self.U,) or acts.min() < 0 or acts.max() >= N_ACTIONS:
            raise ValueError(f"need one action in 0..8 per drone ({self.U}), got {actions!r}")
        cell = self.cell
        target = self.neighbour[cell, acts]
        move = (target != cell) & self.active
        leg_s = np.where(move, self.leg_s[cell, target], 0.0)
        # A drone may take this minute only if it can still return home afterwards in time
        # and within the usable battery; otherwise it heads home now.
        new_cell = np.where(move, target, cell)
        after_flight = self.flight_s + leg_s
        ret_min = self.home_min[new_cell]
        fits_time = self.minute + 1 + ret_min <= self.S
        fits_energy = self._spent_j(after_flight + self.home_s[new_cell], self.minute + 1 + ret_min) <= self.usable_j + 1e-6
        ok = self.active & fits_time & fits_energy
        self._sensed_log.append(ok & ~move)
        self._moved_log.append(ok & move)
        self._cell_log.append(new_cell)  # = the current cell where a drone senses
        self.cell = np.where(ok, new_cell, cell)
        self.flight_s = np.where(ok, after_flight, self.flight_s)
        self.active &= ok
        self.minute += 1
        if self.minute < self.S and self.active.any():
            # inactive drones have already headed home; their airtime is fixed below
            return self._zero_rewards.copy(), None
        return self._end_period()

    def _end_period(self) -> tuple[np.ndarray, PeriodOutcome]:
        g, pm = self.world.grid, self.world.power
        sensed, moved, cells = np.stack(self._sensed_log), np.stack(self._moved_log), np.stack(self._cell_log)
        ones = cells * self.S + np.arange(len(cells))[:, None]  # (minutes, U) sensed index n·S + s
        # Each drone's airtime: the minutes it acted (flying or sensing), then the way home.
        acted = (sensed | moved).sum(0)
        ret_s = self.home_m[self.cell] / pm.speed_mps
        airtime = acted + self.home_min[self.cell]
        flight = self.flight_s + ret_s
        cost = self._spent_j(flight, airtime) / pm.battery_j
        dest = g.nearest_station[self.cell]
        ex = Execution(
            ones=tuple(ones[sensed[:, u], u].astype(np.int32) for u in range(self.U)),
            cost=cost,
            dest=dest.astype(np.int64),
            visits=tuple(np.concatenate([self.start_cell[u : u + 1], cells[moved[:, u], u]]).astype(np.int64)
                         for u in range(self.U)),
        )
        out = self.world.execute(ex)
        if not self.world.done:
            self._start_period()
        return out.rewards, out
