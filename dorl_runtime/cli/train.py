"""`dorl train`: train a learning method (DO-RL) with PPO, with progress, logs and checkpoints."""

from __future__ import annotations

import argparse
import csv
import json
import signal
import time
from pathlib import Path
from typing import Any

from dorl_runtime.cli.errors import UserError
from dorl_runtime.methods.catalog import LEARNING_METHODS, SELECTOR_NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="Train DO-RL's direction policy with multi-agent PPO (CTDE).",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Trains on the training split of the testbed (first 80% of periods), "
        "evaluates on the evaluation split every learner.eval_interval episodes, and writes "
        "train.csv, eval.csv, TensorBoard events, checkpoint.pt (resumable) and policy.npz "
        "(what a drone runs) to --out. The configuration file holds scenario fields at the top "
        "level and PPO fields in a [learner] table (`dorl train --show-learner` lists them)."
    )
    p.add_argument("--method", default="do-rl", help=f"Method to train: {', '.join(LEARNING_METHODS)} (default do-rl).")
    p.add_argument("--config", metavar="FILE", help="TOML or YAML: scenario fields, plus a [learner] table.")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
        help="Override a field: scenario (drones=32, grid.rows=10) or learner (learner.epochs=10); repeatable.",
    )
    p.add_argument("--episodes", type=int, default=None, help="Training episodes (default 5000).")
    p.add_argument("--seed", type=int, default=None, help="Learner seed (default 0).")
    p.add_argument("--out", default=None, metavar="DIR", help="Run folder (default runs/<method>-seed<S>).")
    p.add_argument("--resume", action="store_true", help="Continue the run in --out from its checkpoint, exactly.")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--drones", type=int, default=None, help="Drones U (default 16).")
    p.add_argument("--periods", type=int, default=None, help="Periods T per episode (default 8).")
    p.add_argument("--workers", type=int, default=None, help="Worker processes for the worlds (default 2).")
    p.add_argument(
        "--selector", default="auto", choices=list(SELECTOR_NAMES),
        help="Plan selector inside the chosen direction (auto is epos).",
    )
    p.add_argument("--no-progress", action="store_true", help="No progress bar (logs only).")
    p.add_argument("--json", action="store_true", help="Print a JSON summary of the run at the end.")
    p.add_argument("--show-learner", action="store_true", help="List every learner field with its default and exit.")


def load_train_config(args: argparse.Namespace):
    """(ScenarioConfig, LearnerConfig) from --config, --set and the direct flags."""
    # the scenario's and the learner's pydantic configurations (~0.25 s) and yaml: paid by training, not by --help
    import tomllib
    import yaml
    from dorl_runtime.config import ConfigError, apply_overrides, build_config
    from dorl_runtime.coordinator.learner_config import LearnerConfig, build_learner_config, learner_overrides

    scen: dict[str, Any] = {}
    learn: dict[str, Any] = {}
    if args.config:
        p = Path(args.config)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as err:
            raise UserError(f"cannot read configuration file {p}: {err.strerror}") from None
        try:
            data = tomllib.loads(text) if p.suffix == ".toml" else yaml.safe_load(text) if p.suffix in (".yaml", ".yml") else None
        except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
            raise UserError(f"{p}: not valid {p.suffix[1:].upper()}: {err}") from None
        if data is None and p.suffix not in (".yaml", ".yml"):
            raise UserError(f"{p}: unknown configuration format {p.suffix!r}; use .toml or .yaml")
        data = data or {}
        if not isinstance(data, dict):
            raise UserError(f"{p}: the top level must be a table of fields")
        learn = data.pop("learner", None) or {}
        if not isinstance(learn, dict):
            raise UserError(f"{p}: 'learner' must be a table of PPO fields")
        scen = data
    cfg = build_config(scen, args.config or "defaults")
    learner = build_learner_config(learn, args.config or "defaults")
    scen_over = [o for o in args.overrides if not o.startswith("learner.")]
    learn_over: dict[str, Any] = {}
    for o in args.overrides:
        if o.startswith("learner."):
            key, sep, raw = o[len("learner."):].partition("=")
            if not sep:
                raise ConfigError(f"override {o!r} is not of the form learner.field=value")
            learn_over[key.strip()] = yaml.safe_load(raw.strip())
    direct = {"testbed": args.testbed, "drones": args.drones, "periods": args.periods}
    scen_over += [f"{k}={v}" for k, v in direct.items() if v is not None]
    if scen_over:
        cfg = apply_overrides(cfg, scen_over)
    learn_over |= {k: v for k, v in {"episodes": args.episodes, "seed": args.seed, "workers": args.workers}.items()
                   if v is not None}
    if learn_over:
        learner = learner_overrides(learner, learn_over)
    assert isinstance(learner, LearnerConfig)
    return cfg, learner


def _progress(enabled: bool, total: int, done: int):
    # rich's progress bar and console: ~0.1 s of import, paid by training, not by --help
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    prog = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes  reward {task.fields[reward]}  eval overall {task.fields[overall]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
        transient=False,
    )
    task = prog.add_task("train", total=total, completed=done, reward="-", overall="-")
    return prog, task


def run(args: argparse.Namespace) -> int:
    # the learner's configuration: pydantic, ~0.25 s of import, paid by this command, not by --help
    from dorl_runtime.config import describe_fields
    from dorl_runtime.coordinator.learner_config import LearnerConfig

    if args.show_learner:
        for name, default, desc in describe_fields(LearnerConfig, "learner."):
            print(f"{name:28s} {default:>10s}  {desc}")
        return 0

    # torch: ~2 s of import, paid only when training (not by --help or --show-learner); the method
    # registry, testbeds and worlds (numpy, the world model: ~0.8 s) with it
    from dorl_runtime.policy.numpy_policy import PolicyFileError
    from dorl_runtime.coordinator.trainer import CHECKPOINT_FILE, CheckpointError, convergence_episode
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed
    from dorl_runtime.env.vecenv import WorkerError
    from dorl_runtime.env.world import WorldError
    from dorl_runtime.logs import get_logger
    from dorl_runtime.methods.registry import METHODS
    from dorl_runtime.methods.selectors import SelectorUnavailable

    if args.method not in LEARNING_METHODS:
        raise UserError(f"unknown method {args.method!r} for training; choose one of {', '.join(LEARNING_METHODS)}")
    cfg, learner = load_train_config(args)
    out = Path(args.out or f"runs/{args.method}-seed{learner.seed}")
    if not args.resume and any((out / f).exists() for f in (CHECKPOINT_FILE, "train.csv")):
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    log = get_logger("train")
    try:
        tb = load_testbed(cfg.testbed)
        trainer = METHODS[args.method].build_trainer(cfg, learner, tb.values, out_dir=out, selector=args.selector,
                                                     resume=args.resume)
    except (TestbedError, WorldError, CheckpointError, SelectorUnavailable, PolicyFileError) as err:
        raise UserError(str(err)) from None
    describe = trainer.env.describe()
    log.info("training", method=args.method, episodes=learner.episodes, start=trainer.episode, drones=cfg.drones,
             periods=cfg.periods, testbed=cfg.testbed, selector=describe.get("selector"), out=str(out))

    def on_sigint(signum, frame):  # first Ctrl-C: finish the update, checkpoint, stop
        trainer.request_stop()
        log.warning("stopping after this update; Ctrl-C again to abort without a checkpoint")
        signal.signal(signal.SIGINT, signal.default_int_handler)

    previous = signal.signal(signal.SIGINT, on_sigint)
    prog, task = _progress(not args.no_progress, learner.episodes, trainer.episode)
    start_episode, t0 = trainer.episode, time.perf_counter()
    last_eval: dict[str, Any] = {}

    def on_update(row: dict[str, Any]) -> None:
        if row.get("eval"):
            last_eval.update({m: v["mean"] for m, v in row["eval"].items()})
        prog.update(task, completed=row["episode"], reward=f"{row['reward']:.3f}",
                    overall=f"{last_eval['overall']:.3f}" if last_eval else "-")

    try:
        with prog:
            trainer.train(on_update)
    except WorkerError as err:
        raise UserError(str(err)) from None
    finally:
        signal.signal(signal.SIGINT, previous)
        trainer.close()
    wall = time.perf_counter() - t0
    episodes = trainer.episode - start_episode
    conv = None
    train_csv = out / "train.csv"
    if train_csv.exists():
        with train_csv.open(newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            conv = convergence_episode([int(r["episode"]) for r in rows], [float(r["reward"]) for r in rows])
    summary = {
        "method": args.method,
        "out": str(out),
        "episodes": trainer.episode,
        "stopped_early": trainer.episode < learner.episodes,
        "wall_s": round(wall, 2),
        "episodes_per_s": round(episodes / wall, 3) if wall > 0 else None,
        "convergence_episode": conv,
        "eval": last_eval,
        "policy": str(out / "policy.npz"),
        "checkpoint": str(out / CHECKPOINT_FILE),
        "timings_s": {k: round(v, 2) for k, v in trainer.timings.items()},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{trainer.episode} episodes in {wall:.0f} s ({summary['episodes_per_s']} episodes/s); "
              f"policy {summary['policy']}; resumable checkpoint {summary['checkpoint']}")
        if last_eval:
            print("last evaluation (eval split): " + ", ".join(f"{k} {v:.4f}" for k, v in last_eval.items()))
    return 130 if summary["stopped_early"] else 0
