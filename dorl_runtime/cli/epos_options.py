"""The EPOS options, declared once for `dorl epos run`, `dorl swarm up` and `dorl swarm run`.

The cost names offered are the EPOS core's own (`epos/cost_names.py`, which the help reads
without numpy); a name outside them is refused by `EposConfig`,
whose message names the option, as one line (exit 2).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from dorl_runtime.cli.errors import UserError
from dorl_runtime.epos.cost_names import GLOBAL_COSTS, LOCAL_COSTS

if TYPE_CHECKING:
    from dorl_runtime.epos.problem import EposConfig


def weights(text: str) -> float | tuple[float, ...]:
    """`0.3` (one weight for every agent) or `0.1,0.2,...` (one per agent, in dataset order)."""
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number or comma-separated numbers") from None
    return values[0] if len(values) == 1 else values


def add_epos_options(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    p.add_argument("--global-cost", default="rmse", metavar="NAME",
                   help=f"Global cost: {', '.join(GLOBAL_COSTS)} (default rmse, the paper's).")
    p.add_argument("--local-cost", default="disc", metavar="NAME",
                   help=f"Local cost of a plan: {', '.join(LOCAL_COSTS)}: its cost, its index, or "
                   "1 - cost (default disc).")
    p.add_argument("--alpha", type=weights, default=0.0, help="Unfairness weight, or one per agent (a,b,...).")
    p.add_argument("--beta", type=weights, default=0.0, help="Local-cost weight, or one per agent (b1,b2,...).")
    p.add_argument("--iterations", type=int, default=40, help="EPOS iterations per run (default 40).")
    p.add_argument("--children", type=int, default=2, help="Children per tree node (default 2).")
    p.add_argument("--plans", type=int, default=None, metavar="N", help="Use at most N plans per agent.")
    p.add_argument("--seed", type=int, default=0,
                   help="Tie-break seed; 0 breaks ties as I-EPOS does (default 0).")


def epos_config_from_args(args: argparse.Namespace, timeout: float | None = None) -> EposConfig:
    # the EPOS core's problem module loads numpy (~0.15 s): paid by a run, not by the EPOS commands' --help
    from dorl_runtime.epos.problem import EposConfig

    try:
        return EposConfig(
            global_cost=args.global_cost, local_cost=args.local_cost, alpha=args.alpha, beta=args.beta,
            iterations=args.iterations, children=args.children, seed=args.seed, timeout=timeout,
        )
    except ValueError as err:
        raise UserError(str(err)) from None
