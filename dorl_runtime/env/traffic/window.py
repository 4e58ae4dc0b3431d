"""The sensed window: a rectangle of square cells laid over a SUMO network.

Cell index n = row·cols + col with row 0 to the NORTH. SUMO's y grows northwards, so
row = floor((y_top − y) / cell) and col = floor((x − x_left) / cell).
"""

from __future__ import annotations

import gzip
import math
import os
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dorl_runtime.env.traffic.testbed import TestbedError


@dataclass(frozen=True)
class Window:
    x0: float  # west edge (SUMO x)
    y0: float  # south edge (SUMO y)
    width: float
    height: float
    cell: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell) and self.cell > 0):
            raise TestbedError(f"cell size must be a positive number of metres, got {self.cell}")
        for name, side in (("width", self.width), ("height", self.height)):
            if not (math.isfinite(side) and side > 0):
                raise TestbedError(f"window {name} must be a positive number of metres, got {side}")
            n = side / self.cell
            if abs(n - round(n)) > 1e-9:
                raise TestbedError(f"window {name} {side} m must be a positive multiple of the cell size {self.cell} m")

    @property
    def cols(self) -> int:
        return int(round(self.width / self.cell))

    @property
    def rows(self) -> int:
        return int(round(self.height / self.cell))

    @property
    def cells(self) -> int:
        return self.rows * self.cols

    @property
    def y_top(self) -> float:
        return self.y0 + self.height

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Cell index of each (x, y) row of `xy`; −1 where the point lies outside the window."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        row = np.floor((self.y_top - xy[:, 1]) / self.cell).astype(np.int64)
        inside = (col >= 0) & (col < self.cols) & (row >= 0) & (row < self.rows)
        return np.where(inside, row * self.cols + col, -1)

    def as_dict(self) -> dict:
        return {"origin": [self.x0, self.y0], "size": [self.width, self.height], "cell_m": self.cell,
                "rows": self.rows, "cols": self.cols}


def net_bounds(net_file: str | os.PathLike) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of a .net.xml[.gz] from its <location convBoundary>, read lazily."""
    path = Path(net_file)
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rb") as fh:
            for _, elem in ET.iterparse(fh, events=("start",)):
                if elem.tag == "location":
                    parts = [float(v) for v in elem.get("convBoundary", "").split(",")]
                    if len(parts) != 4:
                        break
                    return parts[0], parts[1], parts[2], parts[3]
                if elem.tag in ("edge", "junction"):
                    break  # <location> comes first in every SUMO network
    except (OSError, EOFError, zlib.error, ET.ParseError, ValueError) as err:
        raise TestbedError(f"network {path}: cannot read it ({_why(err)})") from None
    raise TestbedError(f"network {path}: no <location convBoundary=...> element, is it a SUMO .net.xml?")


def _why(err: Exception) -> str:
    if isinstance(err, EOFError):
        return "the compressed file is truncated"
    return f"{type(err).__name__}: {err}" if isinstance(err, zlib.error) else str(err)


def window_in_net(net_file: str | os.PathLike, size: tuple[float, float], cell: float,
                  origin: tuple[float, float] | None = None) -> Window:
    """The window of `size` at `origin` (its south-west corner), or centred in the network's bounds.

    The whole window must lie inside the network's bounds: cells beyond them could only ever
    count zero and would silently dilute every metric.
    """
    xmin, ymin, xmax, ymax = net_bounds(net_file)
    w, h = size
    if origin is None:
        origin = ((xmin + xmax - w) / 2.0, (ymin + ymax - h) / 2.0)
    win = Window(float(origin[0]), float(origin[1]), float(w), float(h), float(cell))
    eps = 1e-6
    if (win.x0 < xmin - eps or win.y0 < ymin - eps or win.x0 + w > xmax + eps or win.y0 + h > ymax + eps
            or not all(math.isfinite(v) for v in (win.x0, win.y0))):
        raise TestbedError(
            f"network {net_file}: window x {win.x0:g}..{win.x0 + w:g}, y {win.y0:g}..{win.y0 + h:g} "
            f"is outside the network bounds x {xmin:g}..{xmax:g}, y {ymin:g}..{ymax:g}"
        )
    return win
