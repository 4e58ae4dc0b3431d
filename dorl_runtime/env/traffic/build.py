"""`dorl traffic build`: a SUMO scenario in, a testbed V[t, n, s] with its provenance out."""

from __future__ import annotations

import datetime as dt
import os
import platform
import shlex
import tempfile
import time
from pathlib import Path

import numpy as np

from dorl_runtime import __version__
from dorl_runtime.env.traffic import gridcity, scenario
from dorl_runtime.env.traffic.counting import CountResult, check_timing, count_vehicles
from dorl_runtime.env.traffic.daily import parse_clock, tile_minutes
from dorl_runtime.env.traffic.testbed import SLOTS, Testbed, TestbedError
from dorl_runtime.env.traffic.tools import sumo_version
from dorl_runtime.env.traffic.window import window_in_net
from dorl_runtime.logs import get_logger

log = get_logger("dorl.traffic")

DEFAULT_CLOCK_S = 8 * 3600  # a user scenario's clock at its begin when neither --clock nor the scenario says

COUNTING_RULE = ("V[t,n,s] = distinct vehicles whose SUMO position (front bumper) lies in cell n after any "
                 "simulation step of traffic minute 30t+s after the warm-up; row 0 = north")


def _clock_text(seconds: float) -> str:
    s = int(round(seconds)) % 86400
    return f"{s // 3600:02d}:{(s % 3600) // 60:02d}"


def _common_provenance(res: CountResult, wall0: float, step_length: float, warmup_min: float) -> dict:
    return {
        "sumo_version": sumo_version(),
        "dorl_runtime_version": __version__,
        "numpy_version": np.__version__,
        "python": platform.python_version(),
        "built_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "build_seconds": round(time.perf_counter() - wall0, 2),
        "sim_seconds": res.sim_seconds,
        "sim_minutes_per_s": round(res.sim_minutes_per_s, 2),
        "step_length_s": step_length,
        "warmup_min": warmup_min,
        "vehicles_departed": res.departed,
        "teleports": res.teleports,
        "counting": COUNTING_RULE,
    }


def build_grid(variant: str = "dense", *, periods: int = 100, seed: int = 1, start_hour: int = 0,
               warmup_min: float = 15.0, step_length: float = 1.0, keep_dir: str | None = None,
               progress: bool = True) -> Testbed:
    """The embedded default city (see gridcity): period 0 starts at `start_hour`:00 of day 0."""
    if variant not in gridcity.VARIANTS:
        raise TestbedError(f"grid variant {variant!r}: choose one of {sorted(gridcity.VARIANTS)}")
    if periods < 1:
        raise TestbedError(f"periods must be ≥ 1, got {periods}")
    if not 0 <= start_hour < 24:
        raise TestbedError(f"start hour must be 0..23, got {start_hour}")
    check_timing(step_length, warmup_min)  # before the city is generated or SUMO starts
    wall0 = time.perf_counter()
    var = gridcity.VARIANTS[variant]
    minutes = periods * SLOTS
    begin_clock = start_hour * 3600.0 - warmup_min * 60.0  # simulated second 0
    end_clock = start_hour * 3600.0 + minutes * 60.0
    with tempfile.TemporaryDirectory(prefix="dorl-grid-") as tmp:
        work = Path(keep_dir).resolve() if keep_dir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        log.info("generating city", variant=variant, periods=periods, seed=seed, dir=str(work))
        net = gridcity.build_network(work)
        edges = gridcity.read_edges(net)
        demand = gridcity.Demand(edges, var, seed)
        trips = work / "city.trips.xml"
        n_trips = gridcity.write_trips(trips, demand, begin_clock, end_clock)
        routes = gridcity.route_trips(work, net, trips, seed)
        log.info("simulating", variant=variant, trips=n_trips, sim_minutes=int(warmup_min + minutes))
        res = count_vehicles(["-n", str(net), "-r", str(routes), "--time-to-teleport", "300"], gridcity.WINDOW,
                             warmup_s=warmup_min * 60.0, minutes=minutes, step_length=step_length, seed=seed,
                             label=f"grid city ({variant})", progress=progress)
    values = res.counts.reshape(periods, SLOTS, -1).transpose(0, 2, 1)
    w = gridcity.WINDOW
    cmd = ["dorl", "traffic", "build", "--source", "grid", "--variant", variant, "--periods", str(periods),
           "--seed", str(seed)]
    if start_hour != 0:
        cmd += ["--start-hour", str(start_hour)]
    if warmup_min != 15.0:
        cmd += ["--warmup", f"{warmup_min:g}"]
    if step_length != 1.0:
        cmd += ["--step-length", f"{step_length:g}"]
    prov = {
        "source": "grid",
        "variant": variant,
        "seed": seed,
        "periods": periods,
        "slots": SLOTS,
        "start_clock": _clock_text(start_hour * 3600),
        "window": w.as_dict(),
        "network": {"generator": "netgenerate --grid + netconvert (dorl_runtime.env.traffic.gridcity)",
                    "junctions": f"{gridcity.NODES}x{gridcity.NODES}", "block_m": gridcity.SPACING,
                    "extent_m": gridcity.EXTENT, "arterial_lines_m": [i * gridcity.SPACING for i in gridcity.ARTERIAL_LINES]},
        "demand": {"model": "hourly seeded trips, daily profile and moving zones (gridcity.PHASES), duarouter",
                   "trips_per_hour_at_mean": var.trips_per_hour, "arterial_only": var.arterial_only,
                   "trips": n_trips},
        "tiled": False,
        "command": shlex.join(cmd),
        **_common_provenance(res, wall0, step_length, warmup_min),
    }
    log.info("built", variant=variant, periods=periods, sim_minutes_per_s=prov["sim_minutes_per_s"],
             vehicles_per_hour=round(float(res.entries.sum()) * 60 / minutes, 1))
    return Testbed(values=values, rows=w.rows, cols=w.cols, cell_m=w.cell, provenance=prov, entries=res.entries)


def build_scenario(source: str | None = None, *, net: str | None = None, routes: list[str] | None = None,
                   additional: list[str] | None = None, origin: tuple[float, float] | None = None,
                   size: tuple[float, float] = (1600.0, 1600.0), cell: float = 200.0, warmup_min: float = 10.0,
                   periods: int = 100, max_minutes: int | None = None, seed: int | None = None,
                   clock: str | None = None, step_length: float = 1.0, progress: bool = True,
                   command: str | None = None) -> Testbed:
    """A user's scenario: a .sumocfg (`source`) or `net` + `routes` [+ `additional`].

    The scenario runs until it has given periods·30 counted minutes, until `max_minutes`, or
    until it runs out of vehicles. A shorter run is repeated over the horizon with the daily
    profile (daily.tile_minutes); `clock` is the time of day at the simulation's begin: by
    default the begin a .sumocfg states (its <time><begin>), else 08:00.
    """
    if periods < 1:
        raise TestbedError(f"periods must be ≥ 1, got {periods}")
    if max_minutes is not None and max_minutes < 1:
        raise TestbedError(f"max minutes must be ≥ 1, got {max_minutes}")
    try:
        clock_s = None if clock is None else parse_clock(clock)
    except ValueError as err:
        raise TestbedError(str(err)) from None
    check_timing(step_length, warmup_min)  # before SUMO starts
    wall0 = time.perf_counter()
    needed = periods * SLOTS
    to_simulate = needed if max_minutes is None else min(needed, max_minutes)
    with tempfile.TemporaryDirectory(prefix="dorl-scenario-") as tmp:
        work = Path(tmp)
        if source is not None:
            if net or routes or additional:
                raise TestbedError("give either a .sumocfg as --source or --net/--routes, not both")
            scen = scenario.from_sumocfg(source, work)
        elif net is not None:
            scen = scenario.from_files(net, list(routes or []), list(additional or []), work)
        else:
            raise TestbedError("no scenario: give --source FILE.sumocfg, or --net and --routes")
        if clock_s is None:
            clock_s = scen.begin % 86400 if scen.begin_given else DEFAULT_CLOCK_S
            clock = _clock_text(clock_s)
        clock0 = clock_s + warmup_min * 60.0  # clock time of the first counted minute
        window = window_in_net(scen.net_file, size, cell, origin)
        scenario.preflight(scen)
        log.info("simulating scenario", scenario=scen.label, window=window.as_dict(), sim_minutes=to_simulate,
                 warmup_min=warmup_min)
        args = list(scen.sumo_args) + ["--route-steps", "0"]  # all routes loaded: 'no vehicles left' is exact
        res = count_vehicles(args, window, warmup_s=warmup_min * 60.0, minutes=to_simulate,
                             step_length=step_length, seed=seed, stop_when_empty=True, label=scen.label,
                             progress=progress)
    counts, entries = res.counts, res.entries
    if res.emptied:
        # the drain after the last departure is no part of the demand pattern: cut it
        keep = max(res.last_departure_minute + 1, 1)
        counts, entries = counts[:keep], entries[:keep]
    tiling = None
    if counts.shape[0] < needed:
        counts, entries, tiling = tile_minutes(counts, entries, needed, clock0, seed if seed is not None else 0)
        log.warning("scenario shorter than requested: repeated with time-of-day scaling",
                    scenario=scen.label, simulated_minutes=tiling["simulated_minutes"], needed_minutes=needed,
                    factor_range=[tiling["factor_min"], tiling["factor_max"]])
    values = counts.reshape(periods, SLOTS, -1).transpose(0, 2, 1)
    prov = {
        "source": str(Path(source).resolve()) if source else str(Path(net).resolve()),
        "variant": None,
        "files": scen.files,
        "seed": seed,
        "periods": periods,
        "slots": SLOTS,
        "start_clock": _clock_text(clock0),
        "scenario_clock_at_begin": clock,
        "window": window.as_dict(),
        "max_minutes": max_minutes,
        "scenario_emptied": res.emptied,
        "tiled": tiling is not None,
        "tiling": tiling,
        "command": command,
        **_common_provenance(res, wall0, step_length, warmup_min),
    }
    return Testbed(values=values, rows=window.rows, cols=window.cols, cell_m=window.cell, provenance=prov,
                   entries=entries)


def default_out(source: str, variant: str) -> Path:
    if source == "grid":
        return Path(f"{variant}.npz")
    name = Path(source).name
    for suffix in (".sumocfg", ".net.xml.gz", ".net.xml", ".xml"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return Path(os.getcwd()) / f"{name}.npz"
