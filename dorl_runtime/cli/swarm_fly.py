"""`dorl swarm fly`: a DO-RL swarm of drone processes on this machine flying one episode per seed."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dorl_runtime.cli.config_options import add_config_options, config_from_args
from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.swarm_checks import check_log_dir, check_timing, read_fault_plan, stop_on_signals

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
    fly.add_argument("--faults", metavar="PLAN", help=(
        "Fault plan (TOML) to apply while flying. Each [[fault]] has an action (kill, freeze, unfreeze, "
        "restart; with network namespaces partition, heal, delay, loss, clear), a time — episode = E "
        "(default 0) and at_period = t (when the first drone has landed period t-1; 0: as the episode "
        "starts) or at_s = seconds into the episode — and targets: agents = [ids], random = n, or "
        "[\"world\"] (the world service: restart; kill or freeze with duration_s; unfreeze). Optional "
        "duration_s undoes it (a kill's is a restart). A killed drone's period completes with the "
        "survivors; a restarted drone is back from the next episode; a restarted world resumes its "
        "episode from its state file. Example: [[fault]] action = \"kill\" at_period = 1 agents = [2]. "
        "The report's faults say what each did and when it landed; each episode's missing says, per "
        "period, which drones did not fly and why."))
    fly.add_argument("--netns", action="store_true", help="Put every drone on its own network namespace "
                     "(implied by network faults).")
    fly.add_argument("--connect", metavar="ENDPOINT", help="Fly on a swarm that already runs (containers, machines): "
                     "its router, e.g. tcp/router:7447. No process is started; wire bytes are not measured.")
    fly.add_argument("--swarm", metavar="NAME", help="With --connect: the swarm's name (the drones' and world's --swarm).")
    fly.add_argument("--epos-timeout", type=float, default=1.0, help="Seconds an EPOS wait lasts before a resend.")
    fly.add_argument("--ready-timeout", type=float, default=60.0,
                     help="Bound on the router, world and drones coming up, seconds (default 60).")
    fly.add_argument("--episode-timeout", type=float, default=600.0, help="Bound on one episode, seconds.")
    fly.add_argument("--log-dir", metavar="DIR", help="Keep the children's logs here (an existing folder).")
    fly.add_argument("--json", action="store_true", help="Print one JSON object (the shape of `dorl evaluate --json`, "
                     "plus communication, episodes and faults).")
    add_config_options(fly)
    # --lease-ms and, for --connect, the swarm's credentials: the options of `dorl swarm run`
    from dorl_runtime.agent.options import add_zenoh_options

    add_zenoh_options(fly)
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


def _fault_plan(args: argparse.Namespace, cfg):
    """The --faults plan, read and checked against the drones, --seeds and --periods before
    anything starts."""
    if not args.faults:
        return None
    # the fly plan's checks (they bring the orchestrator's modules, Zenoh): paid by --faults only
    from dorl_runtime.swarm.fly_faults import check_fly_plan

    return read_fault_plan(args.faults, list(range(cfg.drones)),
                           lambda plan: check_fly_plan(plan, args.seeds, cfg.periods, args.faults), flying=True)


def run_fly(args: argparse.Namespace) -> int:
    if args.connect is not None or args.swarm is not None:
        return _run_remote(args)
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
    check_timing(args, ("epos_timeout", "ready_timeout", "episode_timeout"))
    check_log_dir(args.log_dir)
    cfg = config_from_args(args, drones=args.agents, periods=args.periods, testbed=args.testbed)
    try:
        World(cfg.model_copy(update={"split": "eval"}), load_testbed(cfg.testbed).values, generate_plans=False)
    except (TestbedError, WorldError) as err:
        raise UserError(str(err)) from None
    policy = _policy_path(args, cfg)
    plan = _fault_plan(args, cfg)
    scenario = _scenario_args(args, cfg)
    agent_args = ["--method", args.method, *scenario] + (["--policy", policy] if policy else [])
    spec = FlySpec(
        swarm=SwarmSpec(dataset=None, agents=list(range(cfg.drones)), epos=EposConfig(), netns=args.netns, faults=plan,
                        lease_ms=args.lease_ms, epos_timeout_s=args.epos_timeout,
                        ready_timeout_s=args.ready_timeout, run_timeout_s=args.episode_timeout,
                        log_dir=args.log_dir, agent_args=agent_args),
        seeds=list(range(args.seeds)), method=args.method, world_args=[*scenario, "--set", "split=eval"],
        episode_timeout_s=args.episode_timeout, periods=cfg.periods,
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


def _run_remote(args: argparse.Namespace) -> int:
    """`--connect`: episodes on a swarm that runs elsewhere (swarm/fly_remote.py)."""
    # the remote flyer (asyncio, Zenoh): paid by a fly run only
    import asyncio
    import zenoh
    from dorl_runtime.agent.options import StartupError, credentials_from_args
    from dorl_runtime.swarm.fly_remote import RemoteFlySpec, fly_remote
    from dorl_runtime.swarm.spec import SwarmError

    if args.connect is None or args.swarm is None:
        raise UserError("a remote fly needs both --connect ENDPOINT and --swarm NAME")
    local_only = [f"--{n.replace('_', '-')}" for n in ("policy", "testbed", "netns", "log_dir", "faults")
                  if getattr(args, n)]
    if local_only:
        raise UserError(f"{', '.join(local_only)}: not for a remote fly (the swarm's own drones and world have them)")
    if args.tls_ca:
        raise UserError("--tls-ca: a remote fly joins with user/password only (its observer session has no TLS)")
    cfg = config_from_args(args, drones=args.agents, periods=args.periods)
    try:
        spec = RemoteFlySpec(args.connect, args.swarm, cfg.drones, list(range(args.seeds)),
                             credentials=credentials_from_args(args), method=args.method, periods=cfg.periods,
                             lease_ms=args.lease_ms, ready_timeout_s=args.ready_timeout,
                             episode_timeout_s=args.episode_timeout)
        stop_on_signals()
        report = asyncio.run(fly_remote(spec))
    except (StartupError, SwarmError, ValueError) as err:
        raise UserError(str(err)) from None
    except zenoh.ZError as err:
        raise UserError(f"cannot reach the swarm at {args.connect}: {err}") from None
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    _render(report, cfg.model_copy(update={"testbed": f"swarm {args.swarm}'s"}))
    print(f"wire bytes: {report['communication']['wire_bytes_note']}")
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
    for f in report["faults"]:
        where = (f"landed {f['landed_s']:.3f} s into episode {f['landed_episode']}, period {f['landed_period']}"
                 if f["applied"] else f["reason"] or "not applied")
        note = f" ({f['note']})" if f["note"] else ""
        console.print(f"fault #{f['plan_index'] + 1} {f['action']} {f['targets']}: {where}{note}")
    for ep in report["episodes"]:
        for t, drones in ep["missing"].items():
            for d, why in drones.items():
                console.print(f"episode {ep['episode']} period {t}: drone {d} did not fly: {why}")
