"""The studies of the paper's §6: what each one varies, and the values it takes.

A study varies one parameter (drones, periods, cells, stations, testbed, drones with N = 4U);
`runner.run_study` runs each method for seeds 0..K−1 at each of its points, on the evaluation
split of a testbed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Point:
    """One value of the varied parameter: the scenario fields it sets and the testbed it needs."""

    label: str  # the x value as shown
    x: float | str
    drones: int = 16
    periods: int = 8
    stations: int = 4
    side: int = 8  # cells per side
    variant: str = "dense"
    cfg: Any = None  # a ready ScenarioConfig (dorl demo): used as is, the fields above are ignored


@dataclass(frozen=True)
class Study:
    name: str
    parameter: str  # axis label
    description: str
    points: Callable[[bool], list[Point]]  # quick → points
    paper: str  # where in the paper


def _density(quick: bool) -> list[Point]:
    us = (8, 16) if quick else (8, 16, 24, 32, 40, 48, 56, 64)
    return [Point(str(u), u, drones=u, periods=4 if quick else 8) for u in us]


def _periods(quick: bool) -> list[Point]:
    ts = (2, 4) if quick else (4, 6, 8, 10, 12, 14, 16)
    return [Point(str(t), t, periods=t, drones=8 if quick else 16) for t in ts]


def _cells(quick: bool) -> list[Point]:
    return [Point(str(s * s), s * s, side=s, drones=8 if quick else 16, periods=4 if quick else 8) for s in (8, 10)]


def _stations(quick: bool) -> list[Point]:
    return [Point(str(m), m, stations=m, drones=8 if quick else 16, periods=4 if quick else 8) for m in (4, 9)]


def _vehicles(quick: bool) -> list[Point]:
    return [Point(v, v, variant=v, drones=8 if quick else 16, periods=4 if quick else 8) for v in ("dense", "sparse")]


def _fixed_density(quick: bool) -> list[Point]:
    us = (9, 16) if quick else (9, 16, 25, 36, 49)
    return [Point(str(u), u, drones=u, side=int(round(math.sqrt(4 * u))), periods=4 if quick else 8) for u in us]


def _overall(quick: bool) -> list[Point]:
    kw = {"drones": 8, "periods": 4} if quick else {}
    return [Point(v, v, variant=v, **kw) for v in ("dense", "sparse")]


STUDIES: dict[str, Study] = {
    s.name: s
    for s in (
        Study("density", "drones U", "drone density: 8…64 drones on 64 cells", _density, "§6.3, Fig. 5"),
        Study("periods", "periods T", "number of periods per episode: 4…16", _periods, "§6.3, Fig. 6"),
        Study("cells", "cells N", "map size: 64 and 100 cells (1600 m city, 200 m and 160 m cells)", _cells, "§6.3"),
        Study("stations", "stations M", "charging stations: 4 and 9", _stations, "§6.3"),
        Study("vehicles", "testbed", "vehicle density: the dense and the sparse testbed", _vehicles, "§6.3"),
        Study("fixed-density", "drones U (N = 4U)", "fixed drone density: 9…49 drones, N = 4U cells",
              _fixed_density, "§6.3"),
        Study("overall", "testbed", "overall performance (§6.4): 16 drones, 8 periods, 64 cells, 4 stations",
              _overall, "§6.4, Table"),
    )
}
