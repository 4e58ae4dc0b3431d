"""`dorl traffic build|info`: build a traffic testbed from SUMO, or describe one."""

from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("traffic", help="Build or inspect traffic testbeds (required sensing values V[t,n,s]).",
                   options=_add_options)


def _add_options(p: argparse.ArgumentParser) -> None:
    tsub = p.add_subparsers(dest="traffic_command", required=True, metavar="ACTION")

    b = tsub.add_parser(
        "build", help="Simulate a SUMO scenario with libsumo and count vehicles per cell and minute.",
        description="--source grid (default) builds the embedded generated city (--variant dense|sparse); "
                    "--source FILE.sumocfg, or --net with --routes, builds a user's scenario. A scenario "
                    "shorter than the requested periods is repeated with time-of-day scaling.",
    )
    b.add_argument("--source", default=None, help="'grid' (default) or a .sumocfg file.")
    b.add_argument("--variant", choices=["dense", "sparse"], default=None, help="Grid city demand (default dense).")
    b.add_argument("--net", help="A .net.xml (instead of a .sumocfg).")
    b.add_argument("--routes", help="Route files, comma separated (with --net).")
    b.add_argument("--additional", help="Additional files, comma separated (with --net).")
    b.add_argument("--origin", help="South-west corner x,y of the window in network metres (default: centred).")
    b.add_argument("--size", default=None,
                   help="Window side in metres, or W,H (default 1600; user scenarios only).")
    b.add_argument("--cell", type=float, default=None,
                   help="Cell side in metres (default 200; user scenarios only).")
    b.add_argument("--warmup", type=float, default=None,
                   help="Warm-up minutes dropped before period 0 (default 15 for grid, 10 otherwise).")
    b.add_argument("--periods", type=int, default=100, help="Periods of 30 minutes (default 100 = 50 hours).")
    b.add_argument("--max-minutes", type=int, default=None,
                   help="Simulate at most this many counted minutes of a user's scenario; the rest is tiled.")
    b.add_argument("--seed", type=int, default=None, help="Seed (grid default 1; a scenario keeps its own if unset).")
    b.add_argument("--start-hour", type=int, default=0, help="Grid: clock hour at which period 0 starts (default 0).")
    b.add_argument("--clock", default=None,
                   help="User scenario: time of day at the simulation's begin, for tiling (default: the "
                   ".sumocfg's <begin>, else 08:00).")
    b.add_argument("--step-length", type=float, default=1.0, help="SUMO step in seconds, at most 1 (default 1).")
    b.add_argument("--out", help="Output .npz (default VARIANT.npz or SCENARIO.npz in the current folder).")
    b.add_argument("--keep-dir", help="Grid: keep the generated network, trips and routes in this folder.")
    b.add_argument("--no-progress", action="store_true", help="No progress bar or progress log lines.")
    b.set_defaults(func=run_build)

    info = tsub.add_parser("info", help="Describe a testbed: FILE, or 'dense' / 'sparse' (shipped).")
    info.add_argument("testbed", help="Path to a testbed .npz, or dense / sparse.")
    info.add_argument("--json", action="store_true", help="Print one JSON object.")
    info.set_defaults(func=run_info)


def _floats(text: str, n: tuple[int, ...], flag: str, positive: bool = False) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.replace("x", ",").split(","))
    except ValueError:
        raise UserError(f"{flag} {text!r}: expected numbers separated by commas") from None
    if len(vals) not in n:
        raise UserError(f"{flag} {text!r}: expected {' or '.join(map(str, n))} numbers")
    if not all(math.isfinite(v) and (v > 0 or not positive) for v in vals):
        raise UserError(f"{flag} {text!r}: expected {'positive ' if positive else ''}finite numbers")
    return vals


def _check_build_args(args: argparse.Namespace) -> None:
    """The numbers of a build, refused as one line before a city is generated or SUMO starts."""
    if args.cell is not None and not (math.isfinite(args.cell) and args.cell > 0):
        raise UserError(f"--cell {args.cell}: must be a positive number of metres")
    if args.warmup is not None and not (math.isfinite(args.warmup) and args.warmup >= 0):
        raise UserError(f"--warmup {args.warmup}: must be a number of minutes >= 0")
    if not (math.isfinite(args.step_length) and 0 < args.step_length <= 1):
        raise UserError(f"--step-length {args.step_length}: must be in (0, 1] seconds")
    if abs(60 / args.step_length - round(60 / args.step_length)) > 1e-9:
        raise UserError(f"--step-length {args.step_length}: 60 s must be a whole number of steps (e.g. 1, 0.5, 0.25, 0.1)")
    warmup = args.warmup if args.warmup is not None else 15.0 if (args.source or "grid") == "grid" and not args.net else 10.0
    if abs(warmup * 60 / args.step_length - round(warmup * 60 / args.step_length)) > 1e-9:
        raise UserError(f"--warmup {warmup:g}: must be a whole number of {args.step_length:g} s steps")
    if args.periods < 1:
        raise UserError(f"--periods {args.periods}: must be >= 1")
    if args.max_minutes is not None and args.max_minutes < 1:
        raise UserError(f"--max-minutes {args.max_minutes}: must be >= 1")
    if args.size is not None:
        _floats(args.size, (1, 2), "--size", positive=True)
    if args.origin is not None:
        _floats(args.origin, (2,), "--origin")


def _files(text: str | None) -> list[str]:
    return [p for p in (text or "").split(",") if p]


def _absolute(files: str | None) -> str | None:
    """Comma-separated paths made absolute: the recorded command rebuilds from any folder."""
    return None if files is None else ",".join(str(Path(p).resolve()) for p in _files(files))


def _num(value: float | None) -> str | None:
    """A float as typed again without losing digits (repr: 12.345678 stays 12.345678)."""
    return None if value is None else repr(float(value))


def _scenario_command(args: argparse.Namespace) -> str:
    """The build command as it would be typed again (for the provenance), from the parsed flags."""
    cmd = ["dorl", "traffic", "build"]
    for flag, value in (("--source", _absolute(args.source)), ("--net", _absolute(args.net)),
                        ("--routes", _absolute(args.routes)), ("--additional", _absolute(args.additional)),
                        ("--origin", args.origin), ("--size", args.size),
                        ("--cell", _num(args.cell)), ("--warmup", _num(args.warmup)),
                        ("--periods", str(args.periods)),
                        ("--max-minutes", None if args.max_minutes is None else str(args.max_minutes)),
                        ("--seed", None if args.seed is None else str(args.seed)), ("--clock", args.clock),
                        ("--step-length", _num(args.step_length))):
        if value is not None:
            cmd.append(f"{flag}={value}")
    return shlex.join(cmd)


def run_build(args: argparse.Namespace) -> int:
    # the traffic builder and testbed files load numpy (~0.15 s) and structlog: paid by a build, not by --help
    from dorl_runtime.env.traffic.build import build_grid, build_scenario, default_out
    from dorl_runtime.env.traffic.testbed import TestbedError, save_testbed, testbed_info
    from dorl_runtime.logs import get_logger

    log = get_logger("dorl.traffic")
    _check_build_args(args)
    source = args.source or ("grid" if args.net is None else None)
    try:
        if source == "grid":
            if args.net or args.routes or args.additional or args.origin:
                raise UserError("--net/--routes/--additional/--origin are for a user's scenario, not --source grid")
            if args.size is not None or args.cell is not None:
                # The embedded city's window is fixed (8×8 cells of 200 m); silently ignoring a
                # different geometry would hand back a testbed of the wrong shape.
                raise UserError(
                    "--size/--cell do not apply to --source grid (its window is 1600 m in 8×8 cells of 200 m); "
                    "to count the city with other cells, build it with --keep-dir DIR, then run "
                    "dorl traffic build --net DIR/<net> --routes DIR/<routes> --cell C"
                )
            variant = args.variant or "dense"
            tb = build_grid(variant, periods=args.periods, seed=1 if args.seed is None else args.seed,
                            start_hour=args.start_hour,
                            warmup_min=15.0 if args.warmup is None else args.warmup,
                            step_length=args.step_length, keep_dir=args.keep_dir, progress=not args.no_progress)
            out = Path(args.out) if args.out else default_out("grid", variant)
        else:
            if args.variant:
                raise UserError("--variant is for --source grid only")
            size = _floats(args.size or "1600", (1, 2), "--size")
            origin = _floats(args.origin, (2,), "--origin") if args.origin else None
            tb = build_scenario(
                source, net=args.net, routes=_files(args.routes), additional=_files(args.additional),
                origin=origin, size=(size[0], size[-1]), cell=200.0 if args.cell is None else args.cell,
                warmup_min=10.0 if args.warmup is None else args.warmup, periods=args.periods,
                max_minutes=args.max_minutes, seed=args.seed, clock=args.clock, step_length=args.step_length,
                progress=not args.no_progress, command=_scenario_command(args),
            )
            out = Path(args.out) if args.out else default_out(source or args.net, "")
        save_testbed(out, tb)
    except TestbedError as err:
        raise UserError(str(err)) from None
    info = testbed_info(tb)
    log.info("testbed written", out=str(out), shape=info["shape"], vehicles_per_hour=info["vehicles_per_hour"],
             tiled=tb.provenance.get("tiled"), sim_minutes_per_s=tb.provenance.get("sim_minutes_per_s"))
    return 0


def run_info(args: argparse.Namespace) -> int:
    # the testbed files load numpy (~0.15 s): paid by `traffic info`, not by --help
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed, resolve_testbed_path, testbed_info

    try:
        tb = load_testbed(args.testbed)
    except TestbedError as err:
        raise UserError(str(err)) from None
    info = testbed_info(tb)
    path = resolve_testbed_path(args.testbed).resolve()
    if args.json:
        print(json.dumps({**info, "path": str(path)}))
        return 0
    prov = tb.provenance
    w = prov.get("window", {})
    print(f"testbed        {args.testbed}" + ("" if Path(args.testbed).resolve() == path else f" ({path})"))
    print(f"shape          {info['shape'][0]} periods × {info['shape'][1]} cells ({tb.rows}×{tb.cols}, "
          f"{tb.cell_m:g} m) × {info['shape'][2]} slots = {info['hours']:g} h from {prov.get('start_clock', '?')}")
    print(f"source         {prov.get('source')}" + (f" ({prov['variant']})" if prov.get("variant") else ""))
    print(f"window         origin {w.get('origin')} size {w.get('size')} m")
    vph = info["vehicles_per_hour"]
    print(f"vehicles/hour  {'not recorded' if vph is None else f'{vph:g}'} entering the window")
    print(f"total          {info['total']} vehicle-cell-minutes; busiest cell {info['busiest_cell']['index']} "
          f"(row {info['busiest_cell']['row']}, col {info['busiest_cell']['col']}) with {info['busiest_cell']['total']}")
    pp = info["per_period"]
    print(f"per period     min {min(pp)}  mean {sum(pp) / len(pp):.0f}  max {max(pp)} (period {pp.index(max(pp))})")
    print(f"cell-minute    max {info['max_cell_minute']}  mean {info['mean_cell_minute']:g}  "
          f"empty {100 * info['empty_cell_minutes']:.1f} %")
    print(f"built          {prov.get('built_at')} with {prov.get('sumo_version')}, seed {prov.get('seed')}, "
          f"warm-up {prov.get('warmup_min')} min" + (", TILED (scenario repeated)" if prov.get("tiled") else ""))
    if prov.get("command"):
        print(f"rebuild        {prov['command']}")
    return 0
