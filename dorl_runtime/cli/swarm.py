"""`dorl swarm up`: a router and N agent processes on this machine, R EPOS runs, faults, cost."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dorl_runtime.cli.epos_options import add_epos_options, epos_config_from_args
from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.swarm_credentials import add_credentials_parser
from dorl_runtime.cli.swarm_checks import check_log_dir, check_timing, read_fault_plan, stop_on_signals
from dorl_runtime.cli.swarm_fly import add_fly_parser
from dorl_runtime.cli.swarm_train import add_train_parser

EPOS_GROUP = "EPOS (as `dorl epos run`)"


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("swarm", help="Run a whole swarm on this machine: router, agents, runs, faults; or fly one.",
                   options=_add_options)


def _add_options(p: argparse.ArgumentParser) -> None:
    # agent/options.py loads agent/zconf.py and Zenoh (~35 ms): paid by `dorl swarm`, not by `dorl --help`
    from dorl_runtime.agent.options import add_zenoh_options

    ssub = p.add_subparsers(dest="swarm_command", required=True, metavar="ACTION")
    up = ssub.add_parser("up", help="Start a router and N agents, run EPOS R times, report, stop.")
    up.add_argument("--agents", type=int, default=None,
                    help="Number of agent processes (default: one per agent file of the dataset).")
    src = up.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", metavar="DIR", help="I-EPOS dataset folder (agent_<i>.plans, *.target).")
    src.add_argument("--scenario", metavar="FILE",
                     help="Scenario configuration: the drones' plans of its first period become the dataset.")
    up.add_argument("--target", metavar="FILE", help="Goal file, when the dataset folder has several.")
    up.add_argument("--runs", type=int, default=1, help="EPOS runs to trigger (default 1).")
    up.add_argument("--faults", metavar="PLAN", help="Fault plan (TOML) to apply during the runs.")
    up.add_argument("--netns", action="store_true",
                    help="Put every agent on its own network namespace (implied by network faults).")
    up.add_argument("--all-to-all", action="store_true",
                    help="Comparison mode: every agent shares its plan with every other, no tree.")
    up.add_argument("--cold-repair", action="store_true",
                    help="After a failure survivors re-select from scratch (I-EPOS's reset) instead "
                    "of keeping the selections made so far.")
    up.add_argument("--lease-ms", type=int, default=1000, help="Zenoh lease on every link (default 1000).")
    up.add_argument("--epos-timeout", type=float, default=1.0,
                    help="Seconds an EPOS wait lasts before a resend (default 1).")
    up.add_argument("--ready-timeout", type=float, default=60.0,
                    help="Bound on waiting for the router and the agents to form the tree, seconds (default 60).")
    up.add_argument("--run-timeout", type=float, default=120.0, help="Bound on one run, seconds.")
    up.add_argument("--log-dir", metavar="DIR", help="Keep the router's and agents' logs here (an existing folder).")
    up.add_argument("--json", action="store_true", help="Print one JSON object with every run's report.")
    add_epos_options(up.add_argument_group(EPOS_GROUP))
    up.set_defaults(func=run_up)

    rn = ssub.add_parser("run", help="Trigger EPOS runs on a swarm that already runs (containers, machines).")
    rn.add_argument("--connect", required=True, metavar="ENDPOINT", help="The swarm's router, e.g. tcp/router:7447.")
    rn.add_argument("--swarm", default="default", help="Swarm name (the agents' --swarm).")
    rn.add_argument("--agents", type=int, required=True, help="Wait for agents 0..N-1 to form the tree.")
    rn.add_argument("--runs", type=int, default=1,
                    help="EPOS runs to trigger (default 1), numbered above the last run the agents have seen.")
    rn.add_argument("--ready-timeout", type=float, default=300.0, help="Bound on waiting for the agents, seconds.")
    rn.add_argument("--run-timeout", type=float, default=120.0, help="Bound on one run, seconds.")
    rn.add_argument("--epos-timeout", type=float, default=1.0, help="Seconds before an EPOS resend.")
    rn.add_argument("--json", action="store_true", help="Print one JSON object with every run's report.")
    add_zenoh_options(rn)
    add_epos_options(rn.add_argument_group(EPOS_GROUP))
    rn.set_defaults(func=run_remote)
    add_fly_parser(ssub)
    add_train_parser(ssub)
    add_credentials_parser(ssub)


def _agents_of(dataset: str, n: int | None) -> list[int]:
    # the dataset module loads numpy (~0.15 s): paid by `swarm up`, not by --help
    from dorl_runtime.epos.dataset import agent_ids

    if not Path(dataset).is_dir():
        raise UserError(f"--dataset {dataset}: not a folder")
    ids = list(agent_ids(dataset))
    if not ids:
        raise UserError(f"--dataset {dataset}: no agent_<i>.plans files")
    if n is not None:
        if not 1 <= n <= len(ids):
            raise UserError(f"--agents {n}: the dataset has {len(ids)} agents")
        ids = ids[:n]
    return ids


# what msgpack carries in the run command: a seed outside it cannot reach the agents
_SEED_MIN, _SEED_MAX = -(2**63), 2**64 - 1


def _check_numbers(args: argparse.Namespace) -> None:
    """The numeric options both actions share, refused as one line before anything starts."""
    if args.runs < 1:
        raise UserError(f"--runs {args.runs}: must be >= 1")
    check_timing(args, ("ready_timeout", "run_timeout", "epos_timeout"))
    if args.plans is not None and args.plans < 1:
        raise UserError(f"--plans {args.plans}: must be >= 1")
    if not _SEED_MIN <= args.seed <= _SEED_MAX:
        raise UserError(f"--seed {args.seed}: must be in [-2^63, 2^64 - 1] (it travels as a 64-bit integer)")


def _check_dataset(args: argparse.Namespace, dataset: str) -> None:
    """Read the whole dataset as `dorl epos run` does (every plans file, the target) before any
    process starts: a bad file is refused with its name and line, not by agents that never form."""
    # the dataset reader and the cost names load numpy (~0.15 s): paid by `swarm up`, not by --help
    from dorl_runtime.epos.costs import needs_goal
    from dorl_runtime.epos.dataset import DatasetError, find_target, read_dataset, read_target

    try:
        if args.target is not None and not Path(args.target).is_file():
            raise DatasetError(f"--target {args.target}: no such file")
        need = needs_goal(args.global_cost)
        read_dataset(dataset, max_plans=args.plans, target=args.target, need_target=need)
        if not need and args.target is None:
            # the agents read the folder's target whether or not the cost needs one
            found = find_target(Path(dataset))
            if found is not None:
                read_target(found)
    except DatasetError as err:
        raise UserError(str(err)) from None
    except OSError as err:
        raise UserError(f"--dataset {dataset}: {err.filename or ''}: {err.strerror}") from None


def _check_plan_runs(path: str, plan, runs: int) -> None:
    for f in plan.faults:
        if f.run >= runs:
            raise UserError(f"{path}: fault #{f.index + 1} ({f.action}) is for run {f.run}, but "
                            f"--runs {runs} makes runs 0..{runs - 1} (it would never be applied)")


def run_remote(args: argparse.Namespace) -> int:
    # the orchestrator (asyncio, Zenoh session, agent runtime): ~100 ms of import every `dorl` would pay
    import asyncio
    import zenoh
    from dorl_runtime.agent.keys import check_name
    from dorl_runtime.agent.options import StartupError, credentials_from_args
    from dorl_runtime.swarm.orchestrator import swarm_up
    from dorl_runtime.swarm.report import render_text
    from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

    if args.agents < 1:
        raise UserError(f"--agents {args.agents}: must be >= 1")
    _check_numbers(args)
    try:
        check_name("swarm name", args.swarm)
    except ValueError as err:
        raise UserError(str(err)) from None
    epos = epos_config_from_args(args, timeout=args.epos_timeout)
    try:
        credentials = credentials_from_args(args)
    except StartupError as err:
        raise UserError(str(err)) from None
    spec = SwarmSpec(
        dataset="", agents=list(range(args.agents)), epos=epos, swarm=args.swarm, connect=args.connect,
        credentials=credentials, lease_ms=args.lease_ms,
        ready_timeout_s=args.ready_timeout, run_timeout_s=args.run_timeout, epos_timeout_s=args.epos_timeout,
    )
    stop_on_signals()
    try:
        reports = asyncio.run(swarm_up(spec, args.runs))
    except SwarmError as err:
        raise UserError(str(err)) from None
    except zenoh.ZError as err:
        raise UserError(f"cannot reach the swarm at {args.connect}: {err}") from None
    if args.json:
        print(json.dumps({"swarm": spec.swarm, "agents": args.agents, "mode": "tree",
                          "runs": [r.to_json() for r in reports]}))
    else:
        render_text(reports, spec, sys.stdout)
    return 0 if all(r.completed for r in reports) else 1


def run_up(args: argparse.Namespace) -> int:
    # the orchestrator (asyncio, Zenoh session, agent runtime): ~100 ms of import every `dorl` would pay
    import asyncio
    from dorl_runtime.swarm.orchestrator import swarm_up
    from dorl_runtime.swarm.report import render_text
    from dorl_runtime.swarm.scenario_dataset import dataset_from_scenario
    from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

    _check_numbers(args)
    check_log_dir(args.log_dir)
    dataset = dataset_from_scenario(args.scenario) if args.scenario else args.dataset
    agents = _agents_of(dataset, args.agents)
    for name in ("alpha", "beta"):
        value = getattr(args, name)
        n_files = len(_agents_of(dataset, None))
        if isinstance(value, tuple) and len(value) != n_files:
            raise UserError(f"--{name}: {len(value)} values, but the dataset has {n_files} agents (one each)")
    epos = epos_config_from_args(args, timeout=args.epos_timeout)
    _check_dataset(args, dataset)
    plan = read_fault_plan(args.faults, agents) if args.faults else None
    if plan is not None:
        _check_plan_runs(args.faults, plan, args.runs)
    spec = SwarmSpec(
        dataset=dataset, agents=agents, epos=epos, max_plans=args.plans, faults=plan, target=args.target,
        netns=args.netns, mode="all-to-all" if args.all_to_all else "tree", lease_ms=args.lease_ms,
        epos_timeout_s=args.epos_timeout, ready_timeout_s=args.ready_timeout, run_timeout_s=args.run_timeout,
        log_dir=args.log_dir, warm_repair=not args.cold_repair,
    )
    stop_on_signals()
    try:
        reports = asyncio.run(swarm_up(spec, args.runs))
    except SwarmError as err:
        raise UserError(str(err)) from None
    if args.json:
        print(json.dumps({"swarm": spec.swarm, "agents": len(agents), "mode": spec.mode,
                          "runs": [r.to_json() for r in reports]}))
    else:
        render_text(reports, spec, sys.stdout)
    return 0 if all(r.completed for r in reports) else 1
