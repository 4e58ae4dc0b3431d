"""`dorl swarm train`: a DO-RL swarm of learning drone processes, a learner and the world, on this
machine, writing `dorl train`'s run folder."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.swarm_checks import check_log_dir, check_timing, read_fault_plan, stop_on_signals


def add_train_parser(ssub: argparse._SubParsersAction) -> None:
    p = ssub.add_parser(
        "train", help="Start a router, the world, the learner and N learning drones; train; report.",
        description="Every drone is its own OS process that flies with the newest weights it holds and sends "
        "each period's transition to the learner service, which updates exactly as `dorl train` does and "
        "pushes every new version back. --sync: after each batch of learner.envs episodes the swarm waits "
        "for the new version (the same policy.npz as `dorl train` for the same seed); --async (default): "
        "drones never wait, transitions older than learner.max_staleness versions are dropped and counted. "
        "The configuration file holds scenario fields at the top level and PPO fields in a [learner] table, "
        "as `dorl train`'s.")
    p.add_argument("--agents", type=int, default=None, help="Drone processes U (default: the scenario's, 16).")
    p.add_argument("--episodes", type=int, default=None, help="Training episodes (default 5000).")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--sync", dest="mode", action="store_const", const="sync",
                      help="Wait for each new version before the next batch of episodes (reproduces `dorl train`).")
    mode.add_argument("--async", dest="mode", action="store_const", const="async",
                      help="Never wait for weights; stale transitions are dropped (the default).")
    p.set_defaults(mode="async")
    p.add_argument("--seed", type=int, default=None, help="Learner seed; episode k flies seed episode_seed(S, k) (default 0).")
    p.add_argument("--out", default=None, metavar="DIR", help="Run folder (default runs/do-rl-seed<S>).")
    p.add_argument("--resume", action="store_true", help="Continue the run in --out from its checkpoint.")
    p.add_argument("--periods", type=int, default=None, help="Periods T per episode (default 8).")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--config", metavar="FILE", help="TOML or YAML: scenario fields, plus a [learner] table.")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="Override a field: scenario (grid.rows=10) or learner (learner.envs=4); repeatable.")
    p.add_argument("--netns", action="store_true",
                   help="Put every drone, and the learner, on its own network namespace (implied by network faults).")
    p.add_argument("--faults", metavar="PLAN", help=(
        "TOML fault plan, as `swarm fly --faults` (episode = the n-th episode flown, re-flown ones included; "
        "at_period or at_s), with one more target: agents = [\"learner\"] — kill (duration_s: restarted, "
        "resuming from its checkpoint), restart, freeze/unfreeze, and with namespaces partition/heal/delay/"
        "loss/clear on its link. The report names each fault, when it landed, the learner's restarts, the "
        "transitions lost and the episodes re-flown (sync)."))
    p.add_argument("--lease-ms", type=int, default=1000, help="Zenoh lease on every link (default 1000).")
    p.add_argument("--epos-timeout", type=float, default=1.0, help="Seconds an EPOS wait lasts before a resend.")
    p.add_argument("--ready-timeout", type=float, default=60.0,
                   help="Bound on the router, world, learner and drones coming up, seconds (default 60).")
    p.add_argument("--episode-timeout", type=float, default=600.0, help="Bound on one episode, seconds.")
    p.add_argument("--version-timeout", type=float, default=600.0,
                   help="Bound on waiting for the learner's next version (sync) and its last update, seconds.")
    p.add_argument("--log-dir", metavar="DIR", help="Keep the children's logs here (an existing folder).")
    p.add_argument("--json", action="store_true", help="Print one JSON object: episodes, updates, wall time, "
                   "episodes/s, communication by kind, the learner's drops and masks.")
    p.set_defaults(func=run_train)


def _write_configs(folder: Path, cfg, learner) -> tuple[Path, Path]:
    """The resolved scenario for the world and the drones, and scenario + [learner] for the
    learner: every process reads exactly the configuration this command resolved."""
    # yaml: only a training run writes these files
    import yaml

    scenario = cfg.model_dump(mode="json", exclude_computed_fields=True)
    world = folder / "scenario.yaml"
    world.write_text(yaml.safe_dump(scenario), encoding="utf-8")
    full = folder / "learner.yaml"
    full.write_text(yaml.safe_dump({**scenario, "learner": learner.model_dump(mode="json")}), encoding="utf-8")
    return world, full


def _fault_plan(args: argparse.Namespace, cfg, learner):
    """The --faults plan, read and checked against the drones, --episodes and --periods before
    anything starts."""
    if not args.faults:
        return None
    # the training plan's checks (they bring the orchestrator's modules, Zenoh): paid by --faults only
    from dorl_runtime.swarm.train import check_train_plan

    return read_fault_plan(args.faults, list(range(cfg.drones)),
                           lambda plan: check_train_plan(plan, learner.episodes, cfg.periods, args.faults),
                           flying=True)


def run_train(args: argparse.Namespace) -> int:
    # the orchestrator (asyncio, Zenoh), the configuration, the testbed reader and the world model:
    # paid by a training run only
    import asyncio
    from dorl_runtime.cli.train import load_train_config
    from dorl_runtime.coordinator.learner_config import CHECKPOINT_FILE
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.world import World, WorldError
    from dorl_runtime.epos.problem import EposConfig
    from dorl_runtime.swarm.spec import SwarmError, SwarmSpec
    from dorl_runtime.swarm.train import TrainSpec, swarm_train

    if args.agents is not None and args.agents < 1:
        raise UserError(f"--agents {args.agents}: must be >= 1")
    check_timing(args, ("epos_timeout", "ready_timeout", "episode_timeout", "version_timeout"))
    check_log_dir(args.log_dir)
    args.drones, args.workers = args.agents, None  # what load_train_config reads besides ours
    cfg, learner = load_train_config(args)
    plan = _fault_plan(args, cfg, learner)
    if cfg.testbed not in ("dense", "sparse"):  # every process reads the same file, wherever it runs from
        cfg = cfg.model_copy(update={"testbed": str(Path(cfg.testbed).resolve())})
    out = Path(args.out or f"runs/do-rl-seed{learner.seed}").resolve()
    if not args.resume and any((out / f).exists() for f in (CHECKPOINT_FILE, "train.csv")):
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    try:
        values = load_testbed(cfg.testbed).values
        for split in ("train", "eval"):  # the world flies the train split, the learner evaluates on eval
            World(cfg.model_copy(update={"split": split}), values, generate_plans=False)
    except (TestbedError, WorldError) as err:
        raise UserError(str(err)) from None
    stop_on_signals()
    with tempfile.TemporaryDirectory(prefix="dorl-train-") as tmp:
        scenario, full = _write_configs(Path(tmp), cfg, learner)
        agent_args = ["--method", "do-rl", "--train", "--config", str(scenario)]
        learner_args = ["--config", str(full), "--out", str(out), f"--{args.mode}", "--world-metrics"]
        spec = TrainSpec(
            swarm=SwarmSpec(dataset=None, agents=list(range(cfg.drones)), epos=EposConfig(), netns=args.netns,
                            lease_ms=args.lease_ms, epos_timeout_s=args.epos_timeout,
                            ready_timeout_s=args.ready_timeout, run_timeout_s=args.episode_timeout,
                            log_dir=args.log_dir, agent_args=agent_args, faults=plan),
            episodes=learner.episodes, seed=learner.seed, envs=learner.envs, mode=args.mode, resume=args.resume,
            world_args=["--config", str(scenario), "--set", "split=train"], learner_args=learner_args,
            episode_timeout_s=args.episode_timeout, version_timeout_s=args.version_timeout,
        )
        try:
            report = asyncio.run(swarm_train(spec))
        except SwarmError as err:
            raise UserError(str(err)) from None
    report["out"] = str(out)
    report["policy"] = str(out / "policy.npz")
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    comm = report["communication"]["per_episode"]
    print(f"{report['episodes']} episodes ({report['episodes_flown']} flown here, {report['mode']}) and "
          f"{report['updates']} updates in {report['wall_s']:.0f} s ({report['episodes_per_s']:.3f} episodes/s); "
          f"policy {report['policy']}")
    print("per episode: " + ", ".join(f"{k} {row['messages']:.0f} messages / {row['app_bytes']:.0f} B"
                                     for k, row in comm.items()))
    print(f"learner: {report['learner']}")
    tr = report["transitions"]
    if tr["lost"] or report["faults"]:
        print(f"transitions: {tr['sent']} sent, {tr['received']} received, {tr['lost']} lost; "
              f"{report['episodes_reflown']} episodes re-flown; learner restarts: {report['learner_restarts']}")
        for f in report["faults"]:
            where = (f"episode {f['landed_episode']}, period {f['landed_period']}" if f["applied"]
                     else f"not applied: {f['reason']}")
            print(f"fault #{f['plan_index'] + 1} {f['action']} {f['targets']}: {where}")
    return 0
