"""`dorl swarm fly`: a DO-RL swarm of drone processes on this machine flying one episode per seed."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from dorl_runtime.cli.config_options import add_config_options, config_from_args
from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.swarm_checks import check_log_dir, stop_on_signals

FLY_METHODS = ("do-rl", "epos", "greedy")


def add_fly_parser(ssub: argparse._SubParsersAction) -> None:
    fly = ssub.add_parser(
        "fly", help="Start a router, the world and N drone processes; fly one episode per seed; report.",
        description="Every drone is its own OS process: it picks its direction (do-rl: the policy; epos: at "
        "random; greedy: none), generates its own plans, runs EPOS with the others over the tree, flies, "
        "and sums what the swarm sensed over the tree (the observation round). The world service holds the "
        "true traffic and the ground truth. Prints the metrics of `dorl evaluate` (the same numbers for the "
        "same seeds) and the communication the drones counted by kind.")
    fly.add_argument("--agents", type=int, default=None, help="Drone processes U (default: the scenario's, 16).")
    fly.add_argument("--method", default="do-rl", choices=FLY_METHODS, help="How the drones fly (default do-rl).")
    fly.add_argument("--policy", metavar="FILE", help="do-rl: a policy .npz or a `dorl train` run folder "
                     "(default: the shipped policy).")
    fly.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    fly.add_argument("--periods", type=int, default=None, help="Periods T per episode (default 8).")
    fly.add_argument("--seeds", type=int, default=1, metavar="K", help="Episodes, seeds 0..K-1 (default 1).")
    fly.add_argument("--netns", action="store_true", help="Put every drone on its own network namespace.")
    fly.add_argument("--lease-ms", type=int, default=1000, help="Zenoh lease on every link (default 1000).")
    fly.add_argument("--epos-timeout", type=float, default=1.0, help="Seconds an EPOS wait lasts before a resend.")
    fly.add_argument("--ready-timeout", type=float, default=60.0,
                     help="Bound on the router, world and drones coming up, seconds (default 60).")
    fly.add_argument("--episode-timeout", type=float, default=600.0, help="Bound on one episode, seconds.")
    fly.add_argument("--log-dir", metavar="DIR", help="Keep the children's logs here (an existing folder).")
    fly.add_argument("--json", action="store_true", help="Print one JSON object (the shape of `dorl evaluate --json`, "
                     "plus communication and episodes).")
    add_config_options(fly)
    fly.set_defaults(func=run_fly)


def _scenario_args(args: argparse.Namespace, cfg) -> list[str]:
    """The scenario as every drone and the world must see it: the same file and overrides."""
    out = ["--config", str(Path(args.config).resolve())] if args.config else []
    testbed = cfg.testbed if cfg.testbed in ("dense", "sparse") else str(Path(cfg.testbed).resolve())
    for item in [*args.overrides, f"drones={cfg.drones}", f"periods={cfg.periods}", f"testbed={testbed}"]:
        out += ["--set", item]
    return out


def _policy_path(args: argparse.Namespace, cfg) -> str | None:
    """The do-rl policy file, loaded and checked against the scenario before anything starts."""
    # the policy reader and the method registry's shipped checkpoints (numpy): paid by a fly run only
    from dorl_runtime.env.observation import observation_dim
    from dorl_runtime.methods.evaluation import MethodError, resolve_policy_path
    from dorl_runtime.policy.numpy_policy import NumpyPolicy, PolicyFileError

    if args.method != "do-rl":
        if args.policy:
            raise UserError(f"--policy: the {args.method} method flies no policy")
        return None
    try:
        path = resolve_policy_path(Path(args.policy) if args.policy else None, "do-rl")
        policy = NumpyPolicy.load(path)
        if policy.meta.get("method", "do-rl") != "do-rl":
            raise UserError(f"{path} is a {policy.meta.get('method')!r} policy, not a do-rl one")
        policy.check_fits(observation_dim(cfg.stations, cfg.grid.cells), cfg.drones)
    except (PolicyFileError, MethodError) as err:
        raise UserError(str(err)) from None
    return str(Path(path).resolve())


def run_fly(args: argparse.Namespace) -> int:
    # the orchestrator (asyncio, Zenoh), the testbed reader and the world model: paid by a fly run only
    import asyncio
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.world import World, WorldError
    from dorl_runtime.epos.problem import EposConfig
    from dorl_runtime.swarm.fly import FlySpec, swarm_fly
    from dorl_runtime.swarm.spec import SwarmError, SwarmSpec

    if args.seeds < 1:
        raise UserError(f"--seeds {args.seeds}: need at least 1 seed")
    if args.agents is not None and args.agents < 1:
        raise UserError(f"--agents {args.agents}: must be >= 1")
    for name in ("epos_timeout", "ready_timeout", "episode_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"--{name.replace('_', '-')} {value}: must be a positive number of seconds")
    if args.lease_ms < 100:
        raise UserError(f"--lease-ms {args.lease_ms}: must be >= 100 (a Zenoh lease in milliseconds)")
    check_log_dir(args.log_dir)
    cfg = config_from_args(args, drones=args.agents, periods=args.periods, testbed=args.testbed)
    try:
        World(cfg.model_copy(update={"split": "eval"}), load_testbed(cfg.testbed).values, generate_plans=False)
    except (TestbedError, WorldError) as err:
        raise UserError(str(err)) from None
    policy = _policy_path(args, cfg)
    scenario = _scenario_args(args, cfg)
    agent_args = ["--method", args.method, *scenario] + (["--policy", policy] if policy else [])
    spec = FlySpec(
        swarm=SwarmSpec(dataset=None, agents=list(range(cfg.drones)), epos=EposConfig(), netns=args.netns,
                        lease_ms=args.lease_ms, epos_timeout_s=args.epos_timeout,
                        ready_timeout_s=args.ready_timeout, run_timeout_s=args.episode_timeout,
                        log_dir=args.log_dir, agent_args=agent_args),
        seeds=list(range(args.seeds)), method=args.method, world_args=[*scenario, "--set", "split=eval"],
        episode_timeout_s=args.episode_timeout,
    )
    stop_on_signals()
    try:
        report = asyncio.run(swarm_fly(spec))
    except SwarmError as err:
        raise UserError(str(err)) from None
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    _render(report, cfg)
    return 0


def _render(report: dict, cfg) -> None:
    # rich: the table; paid by a fly run that prints text only
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"swarm fly: {report['method']}, {report['drones']} drone processes, {cfg.periods} periods, "
                        f"{report['seeds']} seeds, {cfg.testbed} testbed, eval split (mean ± std; the world's truth)")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, ms in report["metrics"].items():
        table.add_row(name, f"{ms['mean']:.4f} ± {ms['std']:.4f}")
    comm = Table(title="communication per episode (application bytes, envelope included)")
    for col in ("kind", "messages", "bytes"):
        comm.add_column(col, justify="right" if col != "kind" else "left")
    for kind, row in report["communication"]["per_episode"].items():
        comm.add_row(kind, f"{row['messages']:.0f}", f"{row['app_bytes']:.0f}")
    console = Console()
    console.print(table)
    console.print(comm)
    wire = report["communication"].get("wire_bytes")
    if wire:
        console.print(f"wire bytes on the links to the router ({wire['source']}): {wire['total']}")
    if report["timeouts"]:
        console.print(f"timeouts: {report['timeouts']}")
