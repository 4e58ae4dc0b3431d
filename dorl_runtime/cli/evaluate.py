"""`dorl evaluate`: a method on the evaluation split, every SPEC §2 metric as mean ± std over seeds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dorl_runtime.cli.errors import UserError
from dorl_runtime.methods.catalog import METHOD_DESCRIPTIONS, METHOD_NAMES, SELECTOR_NAMES
from dorl_runtime.cli.config_options import add_config_options, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help=f"Evaluate a method ({', '.join(METHOD_NAMES)}) on the evaluation split over several seeds.",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    listed = "; ".join(f"{name}: {description}" for name, description in METHOD_DESCRIPTIONS.items())
    p.description = ("Runs one episode per seed 0..K-1 on the evaluation split (the last 20% of the "
                     f"testbed's periods) and prints every metric's mean and std over seeds. Methods: {listed}. "
                     "Without --checkpoint, a learning method uses the policy shipped with the package.")
    p.add_argument("--method", required=True, help=f"One of {', '.join(METHOD_NAMES)}.")
    p.add_argument("--checkpoint", default=None, metavar="F", help="A policy .npz, or a `dorl train` run folder.")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--drones", type=int, default=None, help="Drones U (default 16).")
    p.add_argument("--periods", type=int, default=None, help="Periods T per episode (default 8).")
    p.add_argument("--seeds", type=int, default=5, metavar="K", help="Episodes, seeds 0..K-1 (default 5).")
    p.add_argument(
        "--selector", default="auto", choices=list(SELECTOR_NAMES),
        help="Plan selector for do-rl (auto is epos).",
    )
    p.add_argument("--json", action="store_true", help="Print one JSON object {method, seeds, metrics}.")
    add_config_options(p)


def run(args: argparse.Namespace) -> int:
    # the method registry (every method, numpy, the world model: ~0.8 s) and rich: paid by a run, not by --help
    from rich.console import Console
    from rich.table import Table
    from dorl_runtime.policy.numpy_policy import PolicyFileError
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.world import WorldError
    from dorl_runtime.logs import get_logger
    from dorl_runtime.methods.evaluation import EvalRequest, MethodError
    from dorl_runtime.methods.registry import METHODS, evaluate
    from dorl_runtime.methods.selectors import SelectorUnavailable

    if args.method not in METHODS:
        raise UserError(f"unknown method {args.method!r}; choose one of {', '.join(METHODS)}")
    if args.seeds < 1:
        raise UserError(f"--seeds {args.seeds}: need at least 1 seed")
    if args.checkpoint and not METHODS[args.method].learns:
        raise UserError(f"--checkpoint: the {args.method} method does not learn, it takes no checkpoint")
    cfg = config_from_args(args, drones=args.drones, periods=args.periods, testbed=args.testbed)
    log = get_logger("evaluate")
    log.info("evaluating", method=args.method, seeds=args.seeds, drones=cfg.drones, periods=cfg.periods,
             testbed=cfg.testbed)
    try:
        tb = load_testbed(cfg.testbed)
        req = EvalRequest(cfg=cfg, values=tb.values, seeds=tuple(range(args.seeds)),
                          checkpoint=Path(args.checkpoint) if args.checkpoint else None, selector=args.selector)
        out = evaluate(args.method, req)
    except (TestbedError, WorldError, PolicyFileError, MethodError, SelectorUnavailable) as err:
        raise UserError(str(err)) from None
    if args.json:
        print(json.dumps({"method": out["method"], "seeds": out["seeds"], "metrics": out["metrics"]}, indent=2))
        return 0
    table = Table(title=f"{args.method} on the {cfg.testbed} testbed, eval split: {cfg.drones} drones, "
                        f"{cfg.periods} periods, {out['seeds']} seeds (mean ± std)")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, ms in out["metrics"].items():
        table.add_row(name, f"{ms['mean']:.4f} ± {ms['std']:.4f}")
    Console().print(table)
    return 0
