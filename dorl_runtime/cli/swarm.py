"""`dorl swarm up`: a router and N agent processes on this machine, R EPOS runs, faults, cost."""

from __future__ import annotations

import argparse
import json
import signal
import sys


def _weights(text: str) -> float | tuple[float, ...]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number or comma-separated numbers") from None
    return values[0] if len(values) == 1 else values


def add_epos_options(p: argparse.ArgumentParser) -> None:
    """The options of `dorl epos run`, with the same names and defaults."""
    g = p.add_argument_group("EPOS (as `dorl epos run`)")
    g.add_argument("--global-cost", default="rmse", help="rmse (default), var, epos-rmse, rss, xcorr or sqr.")
    g.add_argument("--local-cost", default="disc", help="disc (default), index or pref.")
    g.add_argument("--alpha", type=_weights, default=0.0, help="Unfairness weight, or one per agent (a,b,...).")
    g.add_argument("--beta", type=_weights, default=0.0, help="Local-cost weight, or one per agent (b1,b2,...).")
    g.add_argument("--iterations", type=int, default=40, help="EPOS iterations per run (default 40).")
    g.add_argument("--children", type=int, default=2, help="Children per tree node (default 2).")
    g.add_argument("--plans", type=int, default=None, help="Use at most this many plans per agent.")
    g.add_argument("--seed", type=int, default=0, help="Master seed of the agents' tie-breaking.")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("swarm", help="Run a whole swarm on this machine: router, agents, runs, faults.")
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
    up.add_argument("--run-timeout", type=float, default=120.0, help="Bound on one run, seconds.")
    up.add_argument("--log-dir", metavar="DIR", help="Keep the router's and agents' logs here.")
    up.add_argument("--json", action="store_true", help="Print one JSON object with every run's report.")
    add_epos_options(up)
    up.set_defaults(func=run_up)

    rn = ssub.add_parser("run", help="Trigger EPOS runs on a swarm that already runs (containers, machines).")
    rn.add_argument("--connect", required=True, metavar="ENDPOINT", help="The swarm's router, e.g. tcp/router:7447.")
    rn.add_argument("--swarm", default="default", help="Swarm name (the agents' --swarm).")
    rn.add_argument("--agents", type=int, required=True, help="Wait for agents 0..N-1 to form the tree.")
    rn.add_argument("--runs", type=int, default=1, help="EPOS runs to trigger (default 1).")
    rn.add_argument("--ready-timeout", type=float, default=300.0, help="Bound on waiting for the agents, seconds.")
    rn.add_argument("--run-timeout", type=float, default=120.0, help="Bound on one run, seconds.")
    rn.add_argument("--epos-timeout", type=float, default=1.0, help="Seconds before an EPOS resend.")
    rn.add_argument("--json", action="store_true", help="Print one JSON object with every run's report.")
    from dorl_runtime.cli.zenoh_opts import add_auth_options

    add_auth_options(rn)
    add_epos_options(rn)
    rn.set_defaults(func=run_remote)


def _agents_of(dataset: str, n: int | None) -> list[int]:
    from pathlib import Path

    from dorl_runtime.cli.errors import UserError

    folder = Path(dataset)
    if not folder.is_dir():
        raise UserError(f"--dataset {dataset}: not a folder")
    ids = sorted(int(p.name[6:-6]) for p in folder.glob("agent_*.plans") if p.name[6:-6].isdigit())
    if not ids:
        raise UserError(f"--dataset {dataset}: no agent_<i>.plans files")
    if n is not None:
        if not 1 <= n <= len(ids):
            raise UserError(f"--agents {n}: the dataset has {len(ids)} agents")
        ids = ids[:n]
    return ids


def run_remote(args: argparse.Namespace) -> int:
    import asyncio

    from dorl_runtime.agent.keys import check_name
    from dorl_runtime.cli.errors import UserError
    from dorl_runtime.cli.zenoh_opts import credentials_from_args
    from dorl_runtime.epos.problem import EposConfig
    from dorl_runtime.swarm.orchestrator import SwarmError, SwarmSpec, swarm_up
    from dorl_runtime.swarm.report import render_text

    if args.agents < 1 or args.runs < 1:
        raise UserError("--agents and --runs must be >= 1")
    try:
        check_name("swarm name", args.swarm)
        epos = EposConfig(
            global_cost=args.global_cost, local_cost=args.local_cost, alpha=args.alpha, beta=args.beta,
            iterations=args.iterations, children=args.children, seed=args.seed, timeout=args.epos_timeout,
        )
    except ValueError as err:
        raise UserError(str(err)) from None
    spec = SwarmSpec(
        dataset="", agents=list(range(args.agents)), epos=epos, swarm=args.swarm, connect=args.connect,
        credentials=credentials_from_args(args), lease_ms=args.lease_ms,
        ready_timeout_s=args.ready_timeout, run_timeout_s=args.run_timeout, epos_timeout_s=args.epos_timeout,
    )
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        reports = asyncio.run(swarm_up(spec, args.runs))
    except SwarmError as err:
        raise UserError(str(err)) from None
    except Exception as err:
        if type(err).__name__ == "ZError":
            raise UserError(f"cannot reach the swarm at {args.connect}: {err}") from None
        raise
    if args.json:
        print(json.dumps({"swarm": spec.swarm, "agents": args.agents, "mode": "tree",
                          "runs": [r.to_json() for r in reports]}))
    else:
        render_text(reports, spec, sys.stdout)
    return 0 if all(r.completed for r in reports) else 1


def _terminate(signum, frame):
    raise KeyboardInterrupt


def run_up(args: argparse.Namespace) -> int:
    import asyncio

    from dorl_runtime.cli.errors import UserError
    from dorl_runtime.epos.problem import EposConfig
    from dorl_runtime.swarm.faults import FaultPlanError, load_plan
    from dorl_runtime.swarm.orchestrator import SwarmError, SwarmSpec, swarm_up
    from dorl_runtime.swarm.report import render_text

    if args.runs < 1:
        raise UserError(f"--runs {args.runs}: must be >= 1")
    if args.scenario:
        from dorl_runtime.swarm.scenario import dataset_from_scenario

        dataset = dataset_from_scenario(args.scenario)
    else:
        dataset = args.dataset
    agents = _agents_of(dataset, args.agents)
    for name in ("alpha", "beta"):
        value = getattr(args, name)
        n_files = len(_agents_of(dataset, None))
        if isinstance(value, tuple) and len(value) != n_files:
            raise UserError(f"--{name}: {len(value)} values, but the dataset has {n_files} agents (one each)")
    try:
        epos = EposConfig(
            global_cost=args.global_cost, local_cost=args.local_cost, alpha=args.alpha, beta=args.beta,
            iterations=args.iterations, children=args.children, seed=args.seed, timeout=args.epos_timeout,
        )
        plan = load_plan(args.faults, agents) if args.faults else None
    except (ValueError, FaultPlanError) as err:
        raise UserError(str(err)) from None
    spec = SwarmSpec(
        dataset=dataset, agents=agents, epos=epos, max_plans=args.plans, faults=plan, target=args.target,
        netns=args.netns, mode="all-to-all" if args.all_to_all else "tree", lease_ms=args.lease_ms,
        epos_timeout_s=args.epos_timeout, run_timeout_s=args.run_timeout, log_dir=args.log_dir,
        warm_repair=not args.cold_repair,
    )
    # Ctrl-C and SIGTERM both stop the swarm cleanly, even when this process was started
    # with SIGINT ignored (a background job of a non-interactive shell inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)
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
