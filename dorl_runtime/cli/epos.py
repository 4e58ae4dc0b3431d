"""`dorl epos run`: I-EPOS over a dataset in the reference's format, in one process."""

from __future__ import annotations

import argparse
import dataclasses
import json

from dorl_runtime.cli.epos_options import add_epos_options, epos_config_from_args
from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("epos", help="EPOS collective learning over I-EPOS datasets.", options=_add_options)


def _add_options(p: argparse.ArgumentParser) -> None:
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
    add_epos_options(r)
    r.add_argument("--engine", default="fast", choices=["fast", "cores"],
                   help="fast: vectorised; cores: one agent core per agent over an in-memory bus (same result).")
    r.add_argument("--exact", action="store_true",
                   help="Score every plan densely in I-EPOS's operation order (the reference path, bit-identical "
                   "with I-EPOS; 10-40x slower on sparse 0/1 or integer plans). The default selects the same "
                   "plans: it scores integer plans sparsely and recomputes near ties in the reference's order.")
    r.add_argument("--json", action="store_true", help="Print one JSON object instead of a table.")
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # the EPOS engines and dataset reader load numpy (~0.15 s): paid by a run, not by `dorl --help`
    from dorl_runtime.epos.costs import needs_goal
    from dorl_runtime.epos.dataset import DatasetError, read_dataset
    from dorl_runtime.epos.engine import run_cores
    from dorl_runtime.epos.fast import run_fast

    config = epos_config_from_args(args)
    try:
        data = read_dataset(args.dataset, max_plans=args.plans, target=args.target,
                            need_target=needs_goal(args.global_cost))
        # sparse storage unless --exact; decisions in I-EPOS's arithmetic either way (docs/epos.md)
        problem = data.problem(sparse=not args.exact)
        config = dataclasses.replace(config, arithmetic="reference")
        config.weights(problem.agents)
    except (DatasetError, ValueError) as err:
        raise UserError(str(err)) from None
    if args.engine == "cores":
        result = run_cores(problem, config)
    else:
        result = run_fast(problem, config, measure_bytes=True)
    if args.json:
        out = result.to_json()
        out.update(agents=problem.agents, dim=problem.dim, engine=result.engine)
        print(json.dumps(out))
        return 0
    _print_table(args, problem, result)
    return 0


def _print_table(args, problem, result) -> None:
    # rich's console and table: ~0.1 s of import, paid when a table is printed, not by --json or --help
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
