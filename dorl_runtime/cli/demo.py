"""`dorl demo`: the main job on the embedded default testbed."""

from __future__ import annotations

import argparse
import json

from dorl_runtime.cli.options import add_config_options, config_from_args
from dorl_runtime.logs import get_logger


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="Run the baselines on the shipped dense testbed and print the metrics table.",
        description="Loads the shipped dense testbed (no simulation needed), runs each method on "
        "the evaluation split and prints the SPEC §2 metrics averaged over the periods.",
    )
    p.add_argument("--drones", type=int, default=None, help="Drones U (default 16).")
    p.add_argument("--periods", type=int, default=None, help="Periods T (default 8).")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--seed", type=int, default=None, help="Seed (default 0).")
    p.add_argument("--json", action="store_true", help="Print one JSON object instead of a table.")
    add_config_options(p)
    p.set_defaults(func=run)


def methods_available() -> dict[str, object]:
    """Method name → selector factory (None for methods that choose whole plans themselves)."""
    methods: dict[str, object] = {"greedy": None}
    try:
        from dorl_runtime.epos.selector import EposSelector
    except ImportError:
        return methods
    methods["epos"] = EposSelector
    return methods


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from dorl_runtime.cli.main import UserError
    from dorl_runtime.env.episodes import run_episode
    from dorl_runtime.env.metrics import METRIC_NAMES
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.world import World, WorldError

    cfg = config_from_args(args, drones=args.drones, periods=args.periods, testbed=args.testbed, seed=args.seed)
    log = get_logger("demo")
    try:
        tb = load_testbed(cfg.testbed)
        rows = {}
        for name, factory in methods_available().items():
            world = World(cfg, tb.values, factory() if factory else None, random_destinations=name == "epos")
            method = "greedy" if name == "greedy" else "random-directions"
            log.info("running", method=name, drones=cfg.drones, periods=cfg.periods, testbed=cfg.testbed)
            res = run_episode(world, method, seed=cfg.seed)
            rows[name] = res.mean_metrics()
    except (TestbedError, WorldError) as err:
        raise UserError(str(err)) from None
    if args.json:
        print(json.dumps({"testbed": cfg.testbed, "drones": cfg.drones, "periods": cfg.periods,
                          "seed": cfg.seed, "methods": rows}, indent=2))
        return 0
    table = Table(title=f"{cfg.testbed} testbed, {cfg.drones} drones, {cfg.periods} periods (eval split), seed {cfg.seed}")
    table.add_column("method")
    for m in METRIC_NAMES:
        table.add_column(m, justify="right")
    for name, vals in rows.items():
        table.add_row(name, *(f"{vals[m]:.4f}" for m in METRIC_NAMES))
    Console().print(table)
    return 0
