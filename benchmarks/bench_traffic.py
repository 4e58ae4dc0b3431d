"""Traffic build speed in simulated minutes per second (SUMO through libsumo + counting).

Runs the generated grid city (dense) for one quiet night hour and one evening peak hour, the
same peak without any counting (bare libsumo stepping: what SUMO alone costs), and, where the
shared data folder is present, 15 minutes of the Bologna scenario. Prints figures; asserts nothing.

    python benchmarks/bench_traffic.py            # about a minute on one core
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import libsumo

from dorl_runtime.env.traffic import gridcity
from dorl_runtime.env.traffic.build import build_grid, build_scenario

BOLOGNA = Path(__file__).resolve().parents[2] / "shared" / "data" / "sumo" / "bologna-joined" / "run.sumocfg"


def _grid(label: str, start_hour: int) -> None:
    t = time.perf_counter()
    tb = build_grid("dense", periods=2, start_hour=start_hour, warmup_min=5, progress=False)
    wall = time.perf_counter() - t
    p = tb.provenance
    print(f"{label:34s} {p['sim_minutes_per_s']:7.1f} sim min/s while simulating; whole build "
          f"{p['sim_seconds'] / 60 / wall:6.1f} sim min/s ({wall:5.1f} s, {p['vehicles_departed']} vehicles)")


def _bare_peak() -> None:
    """The same evening peak stepped by libsumo with no subscriptions: SUMO's own share of the time."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        net = gridcity.build_network(work)
        demand = gridcity.Demand(gridcity.read_edges(net), gridcity.VARIANTS["dense"], 1)
        begin = 17 * 3600 - 300
        trips = work / "t.xml"
        gridcity.write_trips(trips, demand, begin, begin + 65 * 60)
        routes = gridcity.route_trips(work, net, trips, 1)
        libsumo.start(["sumo", "-n", str(net), "-r", str(routes), "--no-step-log", "--no-warnings", "--seed", "1",
                       "--duration-log.disable"])
        t = time.perf_counter()
        for _ in range(65 * 60 - 1):
            libsumo.simulationStep()
        wall = time.perf_counter() - t
        libsumo.close()
    print(f"{'grid dense 17:00, SUMO alone':34s} {65 / wall:7.1f} sim min/s (no counting)")


def main() -> None:
    _grid("grid dense 02:00 (night)", 2)
    _grid("grid dense 17:00 (evening peak)", 17)
    _bare_peak()
    if BOLOGNA.is_file():
        t = time.perf_counter()
        tb = build_scenario(str(BOLOGNA), warmup_min=5, periods=1, max_minutes=15, progress=False)
        wall = time.perf_counter() - t
        p = tb.provenance
        print(f"{'bologna joined 08:00 (real city)':34s} {p['sim_minutes_per_s']:7.1f} sim min/s while simulating; "
              f"whole build {p['sim_seconds'] / 60 / wall:6.1f} sim min/s ({wall:5.1f} s)")
    else:
        print(f"bologna: skipped, {BOLOGNA} not found")


if __name__ == "__main__":
    main()
