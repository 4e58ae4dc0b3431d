"""The embedded default city: a generated street grid with a daily demand cycle.

Network. netgenerate builds a 12 × 12 junction grid with 200 m blocks (2.2 km × 2.2 km); the
plain-XML output is then re-typed and re-built with netconvert: four arterial lines in each
direction (x or y = 200, 800, 1400, 2000 m: 2 lanes, 50 km/h, traffic lights where two arterials
cross) and local streets elsewhere (1 lane, 30 km/h, priority junctions). The sensed window is
x, y ∈ [300, 1900] m, so every street runs through the middle of a row or column of 200 m cells
(never along a cell border) and the outer ring road lies just outside the window.

Demand. Trips are drawn hour by hour. Clock hour k (k = 0 is 00:00–01:00 of day 0) gets
Poisson(rate · HOURLY[k mod 24] · day factor) trips with uniform departure times, each from an
origin zone to a destination zone whose shares change over the day (`PHASES`): residential areas
to the centre and the business park in the morning, back out in the evening, the shopping and
leisure area at midday and late evening, regional through traffic via the gateways at the network
border, plus background trips everywhere. Each hour draws from its own generator seeded by
(seed, variant, hour), so the demand of an hour never depends on how long the build is: a short
build is an exact prefix of a long one. Trips are routed by duarouter (fastest path in the empty
network, deterministic). `sparse` draws origins and destinations on arterial streets only, at a
lower rate, so its traffic concentrates on fewer roads.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dorl_runtime.env.traffic.daily import hour_factor
from dorl_runtime.env.traffic.tools import run_tool
from dorl_runtime.env.traffic.window import Window

NODES = 12
SPACING = 200.0
ARTERIAL_LINES = (1, 4, 7, 10)  # grid line indices (both directions) that carry arterials
EXTENT = (NODES - 1) * SPACING
WINDOW = Window(300.0, 300.0, 1600.0, 1600.0, 200.0)
ARTERIAL = {"numLanes": "2", "speed": "13.89", "priority": "3"}
LOCAL = {"numLanes": "1", "speed": "8.33", "priority": "1"}

# zone: (x, y, sigma) in network metres; X = gateways on the border, BG = background (everywhere)
ZONES = {
    "centre": (1100.0, 1100.0, 200.0),
    "housing_nw": (550.0, 1650.0, 250.0),
    "housing_se": (1650.0, 550.0, 250.0),
    "business_ne": (1700.0, 1600.0, 200.0),
    "shops_sw": (550.0, 550.0, 200.0),
}
ZONE_NAMES = (*ZONES, "gateways", "background")
# phase: (centre hour, width in hours, origin shares, destination shares) over ZONE_NAMES
# (centre, housing_nw, housing_se, business_ne, shops_sw, gateways, background)
PHASES = {
    # night: little but regional through traffic and trips home
    "night": (2.5, 2.5, (0.10, 0.05, 0.05, 0.00, 0.10, 0.35, 0.35), (0.10, 0.10, 0.10, 0.00, 0.00, 0.35, 0.35)),
    # morning commute: housing and the region into the centre and the business park
    "morning": (8.0, 1.5, (0.04, 0.35, 0.30, 0.00, 0.03, 0.20, 0.08), (0.45, 0.00, 0.00, 0.35, 0.05, 0.05, 0.10)),
    # midday: errands between centre, shops and business park
    "midday": (12.5, 2.0, (0.30, 0.05, 0.05, 0.20, 0.25, 0.05, 0.10), (0.30, 0.05, 0.05, 0.15, 0.35, 0.05, 0.05)),
    # evening commute: back out, with a stop at the shops
    "evening": (17.5, 1.75, (0.35, 0.03, 0.02, 0.30, 0.10, 0.05, 0.15), (0.00, 0.30, 0.25, 0.00, 0.20, 0.15, 0.10)),
    # late evening: leisure in the south-west and the centre, then home
    "late": (21.5, 1.5, (0.30, 0.05, 0.05, 0.00, 0.40, 0.05, 0.15), (0.10, 0.30, 0.30, 0.00, 0.00, 0.15, 0.15)),
}
VTYPES = (
    ("car", 0.90, 'vClass="passenger" length="4.5" accel="2.6" decel="4.5" sigma="0.5"'),
    ("delivery", 0.08, 'vClass="delivery" length="6.5" accel="2.0" decel="4.0" sigma="0.5" maxSpeed="25"'),
    ("truck", 0.02, 'vClass="truck" length="12" accel="1.2" decel="4.0" sigma="0.5" maxSpeed="22"'),
)


@dataclass(frozen=True)
class Variant:
    name: str
    code: int  # mixed into every seed so that the two variants draw different demand
    trips_per_hour: float  # trips per hour when the daily profile is at its mean (factor 1)
    arterial_only: bool  # origins and destinations on arterial streets only


VARIANTS = {
    "dense": Variant("dense", 1, 2200.0, False),
    "sparse": Variant("sparse", 2, 320.0, True),
}


@dataclass(frozen=True)
class Edges:
    """The drivable edges of the generated city, with what demand sampling needs."""

    ids: tuple[str, ...]
    mid: np.ndarray  # (E, 2) midpoint
    length: np.ndarray  # (E,) lane length in metres
    lanes: np.ndarray  # (E,)
    arterial: np.ndarray  # (E,) bool
    gateway: np.ndarray  # (E,) bool: touches the network border
    reverse: np.ndarray  # (E,) index of the opposite edge, −1 if none


def _line(v: float) -> int:
    return int(round(v / SPACING))


def build_network(workdir: Path) -> Path:
    """netgenerate the grid, re-type its streets, netconvert it; returns the .net.xml path."""
    plain = workdir / "plain"
    plain.mkdir(parents=True, exist_ok=True)
    run_tool("netgenerate", ["--grid", "--grid.number", str(NODES), "--grid.length", f"{SPACING:g}",
                             "--plain-output-prefix", "plain/grid", "--output-file", "plain/raw.net.xml"], cwd=workdir)
    nodes = ET.parse(plain / "grid.nod.xml")
    pos = {}
    for n in nodes.getroot().iter("node"):
        x, y = float(n.get("x")), float(n.get("y"))
        pos[n.get("id")] = (x, y)
        arterial_x, arterial_y = _line(x) in ARTERIAL_LINES, _line(y) in ARTERIAL_LINES
        # signals where two arterials cross; elsewhere the arterial has the right of way
        n.set("type", "traffic_light" if arterial_x and arterial_y else "priority")
    nodes.write(plain / "city.nod.xml")
    edges = ET.parse(plain / "grid.edg.xml")
    for e in edges.getroot().iter("edge"):
        (x1, y1), (x2, y2) = pos[e.get("from")], pos[e.get("to")]
        line = _line(y1) if abs(y1 - y2) < 1e-6 else _line(x1)  # horizontal street: its y line
        for k, v in (ARTERIAL if line in ARTERIAL_LINES else LOCAL).items():
            e.set(k, v)
    edges.write(plain / "city.edg.xml")
    net = workdir / "city.net.xml"
    # connections are recomputed (lane numbers changed), so grid.con.xml is not passed on
    run_tool("netconvert", ["--node-files", "plain/city.nod.xml", "--edge-files", "plain/city.edg.xml",
                            "--output-file", net.name, "--no-warnings"], cwd=workdir)
    return net


def read_edges(net: Path) -> Edges:
    import sumolib  # sumolib: 0.2 s of import, and `dorl` loads this module for every command

    n = sumolib.net.readNet(str(net))
    ids, mid, length, lanes, art, gate = [], [], [], [], [], []
    for e in sorted(n.getEdges(), key=lambda e: e.getID()):  # sorted: independent of XML order
        (x1, y1), (x2, y2) = e.getFromNode().getCoord(), e.getToNode().getCoord()
        ids.append(e.getID())
        mid.append(((x1 + x2) / 2, (y1 + y2) / 2))
        length.append(e.getLength())
        lanes.append(e.getLaneNumber())
        line = _line(y1) if abs(y1 - y2) < 1e-6 else _line(x1)
        art.append(line in ARTERIAL_LINES)
        border = {0, NODES - 1}
        gate.append(bool({_line(x1), _line(y1), _line(x2), _line(y2)} & border))
    index = {eid: i for i, eid in enumerate(ids)}
    rev = np.full(len(ids), -1, dtype=np.int64)
    for i, eid in enumerate(ids):
        e = n.getEdge(eid)
        for cand in e.getToNode().getOutgoing():
            if cand.getToNode() == e.getFromNode():
                rev[i] = index[cand.getID()]
    return Edges(tuple(ids), np.array(mid), np.array(length), np.array(lanes), np.array(art),
                 np.array(gate), rev)


def _phase_mix(hour_of_day: float, which: int) -> np.ndarray:
    """Zone shares (origins: which = 0, destinations: 1) at a time of day, blended over the phases."""
    w, mix = [], []
    for centre, width, orig, dest in PHASES.values():
        d = abs(hour_of_day - centre)
        d = min(d, 24.0 - d)  # circular: 23:00 is close to 01:00
        w.append(np.exp(-0.5 * (d / width) ** 2))
        mix.append(orig if which == 0 else dest)
    w = np.array(w) / np.sum(w)
    out = w @ np.array(mix)
    return out / out.sum()


class Demand:
    """Seeded trips of the grid city, one clock hour at a time."""

    def __init__(self, edges: Edges, variant: Variant, seed: int) -> None:
        self.edges = edges
        self.variant = variant
        self.seed = int(seed)
        ok = edges.arterial if variant.arterial_only else np.ones(len(edges.ids), dtype=bool)
        self.candidates = np.flatnonzero(ok)
        c = self.candidates
        self.zone_edges: list[tuple[np.ndarray, np.ndarray]] = []  # (edge indices, probabilities)
        for x, y, sigma in ZONES.values():
            d2 = ((edges.mid[c] - (x, y)) ** 2).sum(axis=1)
            p = edges.lanes[c] * np.exp(-0.5 * d2 / sigma**2)
            self.zone_edges.append((c, p / p.sum()))
        g = c[edges.gateway[c]]
        self.zone_edges.append((g, np.full(len(g), 1.0 / len(g))))
        p = edges.lanes[c] * edges.length[c]
        self.zone_edges.append((c, p / p.sum()))

    def _rng(self, *key: int) -> np.random.Generator:
        # offsets keep every entry non-negative (SeedSequence) for hours before day 0 (warm-up)
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.variant.code, *key]))

    def day_factor(self, day: int) -> float:
        """Day-to-day variation of the volume, ±8 %."""
        return float(self._rng(1, day + 10_000).uniform(0.92, 1.08))

    def _draw_edges(self, rng: np.random.Generator, shares: np.ndarray, n: int) -> np.ndarray:
        zone = rng.choice(len(shares), size=n, p=shares)
        out = np.empty(n, dtype=np.int64)
        for z in range(len(shares)):  # fixed zone order: the draws do not depend on dict order
            sel = np.flatnonzero(zone == z)
            if sel.size:
                idx, p = self.zone_edges[z]
                out[sel] = rng.choice(idx, size=sel.size, p=p)
        return out

    def hour(self, k: int) -> dict[str, np.ndarray]:
        """Trips departing in clock hour k: depart (clock s), from/to edge index, positions, type."""
        rng = self._rng(2, k + 1_000_000)
        lam = self.variant.trips_per_hour * hour_factor(k) * self.day_factor(k // 24)
        n = int(rng.poisson(lam))
        depart = np.sort(k * 3600.0 + rng.uniform(0.0, 3600.0, size=n))
        hod = (k % 24) + 0.5
        orig = self._draw_edges(rng, _phase_mix(hod, 0), n)
        dest = self._draw_edges(rng, _phase_mix(hod, 1), n)
        for _ in range(100):  # a trip needs two different streets, and not a U-turn onto its own
            bad = (dest == orig) | (dest == self.edges.reverse[orig])
            if not bad.any():
                break
            dest[bad] = self._draw_edges(rng, _phase_mix(hod, 1), int(bad.sum()))
        keep = (dest != orig) & (dest != self.edges.reverse[orig])
        L = self.edges.length
        dpos = rng.uniform(0.0, 0.8, size=n) * L[orig]
        apos = rng.uniform(0.2, 1.0, size=n) * L[dest]
        vtype = rng.choice(len(VTYPES), size=n, p=[p for _, p, _ in VTYPES])
        return {"depart": depart[keep], "from": orig[keep], "to": dest[keep], "departPos": dpos[keep],
                "arrivalPos": apos[keep], "type": vtype[keep], "hour": np.full(int(keep.sum()), k)}


def write_trips(path: Path, demand: Demand, begin_clock_s: float, end_clock_s: float) -> int:
    """Trips departing in [begin, end) clock seconds, written with times relative to `begin`."""
    ids = demand.edges.ids
    lines = ['<routes>']
    lines += [f'    <vType id="{name}" {attrs}/>' for name, _, attrs in VTYPES]
    n = 0
    for k in range(int(np.floor(begin_clock_s / 3600.0)), int(np.ceil(end_clock_s / 3600.0))):
        h = demand.hour(k)
        for i in range(len(h["depart"])):
            t = h["depart"][i]
            if not (begin_clock_s <= t < end_clock_s):
                continue
            lines.append(
                f'    <trip id="h{k}_{i}" type="{VTYPES[h["type"][i]][0]}" depart="{t - begin_clock_s:.1f}" '
                f'from="{ids[h["from"][i]]}" to="{ids[h["to"][i]]}" departLane="best" departSpeed="max" '
                f'departPos="{h["departPos"][i]:.1f}" arrivalPos="{h["arrivalPos"][i]:.1f}"/>'
            )
            n += 1
    lines.append("</routes>\n")
    path.write_text("\n".join(lines))
    return n


def route_trips(workdir: Path, net: Path, trips: Path, seed: int) -> Path:
    routes = (workdir / "city.rou.xml").resolve()
    run_tool("duarouter", ["--net-file", str(net.resolve()), "--route-files", str(trips.resolve()),
                           "--output-file", str(routes),
                           "--seed", str(seed), "--ignore-errors", "--no-warnings", "--no-step-log",
                           "--routing-threads", "1"], cwd=workdir)
    return routes
