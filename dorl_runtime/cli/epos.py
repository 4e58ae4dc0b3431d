"""`dorl epos run`: I-EPOS over a dataset in the reference's format, in one process."""

from __future__ import annotations

import argparse
import json


def _weights(text: str) -> float | tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number or comma-separated numbers") from None
    return values[0] if len(values) == 1 else values


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("epos", help="EPOS collective learning over I-EPOS datasets.")
    esub = p.add_subparsers(dest="epos_command", required=True, metavar="ACTION")
    r = esub.add_parser(
        "run",
        help="Run I-EPOS over a dataset folder and print its costs per iteration.",
        description="Reads agent_<i>.plans files (one 'cost:v0,v1,...' plan per line) and one *.target "
        "file, runs I-EPOS on a balanced tree (highest agent id at the root, as the reference) "
        "and prints the global cost, local cost and unfairness of every iteration.",
    )
    r.add_argument("--dataset", required=True, metavar="DIR", help="Folder with agent_<i>.plans and a *.target.")
    r.add_argument("--target", default=None, metavar="FILE", help="Goal file, when the folder has several.")
    r.add_argument("--global-cost", default="rmse", choices=["rmse", "var", "epos-rmse", "rss", "xcorr", "sqr"],
                   help="Global cost function (default rmse, the paper's).")
    r.add_argument("--local-cost", default="disc", choices=["disc", "index", "pref"],
                   help="Local cost of a plan: its cost, its index, or 1 - cost (default disc).")
    r.add_argument("--alpha", type=_weights, default=0.0, help="Unfairness weight, or one per agent (a,b,...).")
    r.add_argument("--beta", type=_weights, default=0.0, help="Local-cost weight, or one per agent (b1,b2,...).")
    r.add_argument("--iterations", type=int, default=40, help="Iterations (default 40).")
    r.add_argument("--children", type=int, default=2, help="Children per tree node (default 2).")
    r.add_argument("--plans", type=int, default=None, metavar="N", help="Use at most N plans per agent.")
    r.add_argument("--seed", type=int, default=0, help="Tie-break seed; 0 breaks ties as I-EPOS does (default 0).")
    r.add_argument("--engine", default="fast", choices=["fast", "cores"],
                   help="fast: vectorised; cores: one agent core per agent over an in-memory bus (same result).")
    r.add_argument("--json", action="store_true", help="Print one JSON object instead of a table.")
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dorl_runtime.cli.errors import UserError
    from dorl_runtime.epos.costs import needs_goal
    from dorl_runtime.epos.dataset import DatasetError, read_dataset
    from dorl_runtime.epos.problem import EposConfig

    try:
        config = EposConfig(global_cost=args.global_cost, local_cost=args.local_cost, alpha=args.alpha,
                            beta=args.beta, iterations=args.iterations, children=args.children, seed=args.seed)
        data = read_dataset(args.dataset, max_plans=args.plans, target=args.target,
                            need_target=needs_goal(args.global_cost))
        problem = data.problem()
        config.weights(problem.agents)
    except (DatasetError, ValueError) as err:
        raise UserError(str(err)) from None
    if args.engine == "cores":
        from dorl_runtime.epos.engine import run_cores

        result = run_cores(problem, config)
    else:
        from dorl_runtime.epos.fast import run_fast

        result = run_fast(problem, config, measure_bytes=True)
    if args.json:
        out = result.to_json()
        out.update(agents=problem.agents, dim=problem.dim, engine=result.engine)
        print(json.dumps(out))
        return 0
    _print_table(args, problem, result)
    return 0


def _print_table(args, problem, result) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"I-EPOS on {args.dataset}: {problem.agents} agents, {problem.dim} dimensions, "
                  f"{args.global_cost} / {args.local_cost}")
    for name in ("iteration", "global cost", "local cost", "unfairness", "agents changed"):
        table.add_column(name, justify="right")
    prev = None
    for i, (g, l, u, sel) in enumerate(zip(result.global_cost, result.local_cost, result.unfairness, result.selected)):
        changed = "-" if prev is None else str(sum(a != b for a, b in zip(sel, prev)))
        table.add_row(str(i), f"{g:.6g}", f"{l:.6g}", f"{u:.6g}", changed)
        prev = sel
    console = Console()
    console.print(table)
    per = result.bytes / result.messages if result.messages else 0.0
    console.print(f"messages {result.messages}, bytes {result.bytes} ({per:.0f} per message), "
                  f"wall {result.wall_s * 1000:.1f} ms ({result.engine})")
