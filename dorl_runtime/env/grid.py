"""Grid geometry: cell centres, charging stations, distances.

Coordinates are metres with x to the east and y to the south (row 0 is the north edge), so
cell n = row·cols + col has its centre at ((col + ½)·cell, (row + ½)·cell).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from dorl_runtime.config import ScenarioConfig

# Direction vectors (x east, y south) of the nine actions: 0 stays around the origin station.
DIRECTION_NAMES = ("O", "N", "E", "S", "W", "NE", "SE", "SW", "NW")
_D = math.sqrt(0.5)
DIRECTIONS = np.array(
    [[0, 0], [0, -1], [1, 0], [0, 1], [-1, 0], [_D, -_D], [_D, _D], [-_D, _D], [-_D, -_D]],
    dtype=np.float64,
)
N_ACTIONS = len(DIRECTION_NAMES)


@dataclass(frozen=True)
class Grid:
    rows: int
    cols: int
    cell_m: float
    n_stations: int

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> "Grid":
        return cls(cfg.grid.rows, cfg.grid.cols, cfg.grid.cell_m, cfg.stations)

    @property
    def cells(self) -> int:
        return self.rows * self.cols

    @cached_property
    def centres(self) -> np.ndarray:
        """(N, 2) cell centres in metres."""
        r, c = np.divmod(np.arange(self.cells), self.cols)
        return np.stack([(c + 0.5) * self.cell_m, (r + 0.5) * self.cell_m], axis=1)

    @cached_property
    def station_cells(self) -> np.ndarray:
        """Cell index of each station: centres of a k×k partition, snapped to the cell holding it.

        A partition centre can fall on a cell border (8 cells, k = 2: x = 400 m); taking the
        cell that contains the point (the one to the south-east on a border) is a fixed rule
        every agent applies alike.
        """
        k = math.isqrt(self.n_stations)
        w, h = self.cols * self.cell_m, self.rows * self.cell_m
        out = []
        for i in range(k):  # partition rows, north to south
            for j in range(k):
                x, y = (j + 0.5) * w / k, (i + 0.5) * h / k
                col = min(int(x // self.cell_m), self.cols - 1)
                row = min(int(y // self.cell_m), self.rows - 1)
                out.append(row * self.cols + col)
        return np.array(out, dtype=np.int64)

    @cached_property
    def station_xy(self) -> np.ndarray:
        return self.centres[self.station_cells]

    @cached_property
    def cell_distance(self) -> np.ndarray:
        """(N, N) metres between cell centres."""
        d = self.centres[:, None, :] - self.centres[None, :, :]
        return np.sqrt((d**2).sum(-1))

    @cached_property
    def station_to_cell(self) -> np.ndarray:
        """(M, N) metres from each station to each cell centre."""
        return self.cell_distance[self.station_cells]

    @cached_property
    def nearest_station(self) -> np.ndarray:
        """(N,) the station nearest each cell (ties to the lowest station index)."""
        return np.argmin(self.station_to_cell, axis=0)

    @cached_property
    def strip_width(self) -> np.ndarray:
        """(M,) w = ½ · distance from each station to its nearest other station.

        With a single station there is no other one; half the shorter map side stands in.
        """
        if self.n_stations == 1:
            return np.array([0.5 * min(self.rows, self.cols) * self.cell_m])
        d = self.cell_distance[np.ix_(self.station_cells, self.station_cells)].copy()
        np.fill_diagonal(d, np.inf)
        return 0.5 * d.min(axis=1)

    def search_range(self, station: int, action: int) -> np.ndarray:
        """K(a): the cells a plan of direction `action` may visit from `station`.

        a = 0: cells within w of the station. Otherwise the cells ahead of the station (strictly
        positive progress along a) whose centres lie in the strip of width w along a, to the map
        edge. Near an edge the strip can hold no cell; it then widens to the cells level with
        the station, and if those are too few too, falls back to K(0), so that every direction
        group always has plans.
        """
        c = self.station_xy[station]
        w = self.strip_width[station]
        rel = self.centres - c
        if action == 0:
            return np.flatnonzero(np.hypot(rel[:, 0], rel[:, 1]) <= w + 1e-9)
        d = DIRECTIONS[action]
        along = rel @ d
        perp = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
        in_strip = perp <= 0.5 * w + 1e-9
        ahead = np.flatnonzero(in_strip & (along > 1e-9))
        if ahead.size >= 1:
            return ahead
        level = np.flatnonzero(in_strip & (along > -1e-9))
        if level.size >= 1:
            return level
        return self.search_range(station, 0)
