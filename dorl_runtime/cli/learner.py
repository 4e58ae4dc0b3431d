"""`dorl learner`: the learner service of a DO-RL swarm (dorl_runtime/learner/service.py).

It reads the scenario and the learner configuration the way `dorl train` does (the same
--config file with its [learner] table, the same --set fields), joins the swarm's router as a
client, learns from the transitions the drones send and publishes each new version of the
weights, until SIGTERM. The run folder is `dorl train`'s.

A learner restarted after a crash (what `dorl swarm train` does to a killed learner, or a
supervisor's restart policy) passes `--resume-if-present`: it resumes from the folder's
checkpoint when there is one and starts the run otherwise. The service checkpoints at start and
after every update (learner/service.py), so a checkpoint is missing only when the learner died
before it finished starting; what it logged then (eval.csv's row of the untrained policy) is
started over with it.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "learner", help="Run the learner service of a DO-RL swarm: transitions in, versioned weights out.",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    # agent/options.py loads agent/zconf.py and Zenoh (~35 ms): paid by `dorl learner`, not by `dorl --help`
    from dorl_runtime.agent.options import add_zenoh_options

    p.description = (
        "Subscribes to the drones' transitions (dorl/<swarm>/learn/transition/*), assembles whole "
        "episodes, replays them through the PPO networks and updates exactly as `dorl train` does; "
        "publishes weights version v after update v on learn/weights and answers learn/latest. "
        "Writes `dorl train`'s run folder (train.csv, eval.csv, checkpoint.pt, policy.npz). "
        "--sync: the orchestrator waits for each new version (the same policy as `dorl train` for "
        "the same seed); --async: drones never wait, transitions older than learner.max_staleness "
        "versions are dropped and counted."
    )
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="Router endpoint, e.g. tcp/router:7447 (repeatable for several routers).")
    p.add_argument("--swarm", default="default", help="Swarm name: the key prefix dorl/<swarm>/.")
    p.add_argument("--config", metavar="FILE", help="TOML or YAML: scenario fields, plus a [learner] table.")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="Override a field: scenario (drones=32) or learner (learner.envs=4); repeatable.")
    p.add_argument("--episodes", type=int, default=None, help="Training episodes (default 5000).")
    p.add_argument("--seed", type=int, default=None, help="Learner seed (default 0).")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--drones", type=int, default=None, help="Drones U (default 16).")
    p.add_argument("--periods", type=int, default=None, help="Periods T per episode (default 8).")
    p.add_argument("--workers", type=int, default=None, help="Worker processes of the evaluation worlds (default 2).")
    p.add_argument("--out", default=None, metavar="DIR", help="Run folder (default runs/do-rl-seed<S>).")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="Continue the run in --out from its checkpoint.")
    again.add_argument("--resume-if-present", action="store_true",
                       help="Continue the run in --out from its checkpoint if it has one, else start it "
                       "(a restarted learner: it goes on at the newest version it published).")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--sync", dest="mode", action="store_const", const="sync",
                      help="Update on whole batches of episodes in episode order (drones wait for each version).")
    mode.add_argument("--async", dest="mode", action="store_const", const="async",
                      help="Drones never wait; stale transitions are dropped (the default).")
    p.set_defaults(mode="async")
    p.add_argument("--buffer-mb", type=float, default=64.0,
                   help="Bound on the buffered episodes, MiB (default 64); beyond it transitions are refused and counted.")
    p.add_argument("--close-after", type=float, default=30.0, metavar="S",
                   help="Seconds after an episode's last transition before it closes with its missing steps "
                   "masked (a drone died; default 30).")
    p.add_argument("--world-metrics", action="store_true",
                   help="A simulation: log the world service's ground truth of each episode in train.csv "
                   "(an episode waits, bounded by --close-after, for the world's report).")
    p.add_argument("--no-tensorboard", action="store_true", help="No TensorBoard events (CSV logs only).")
    p.add_argument("--incarnation", type=int, default=0,
                   help="Incarnation number of the liveliness token (default: from the clock).")
    p.add_argument("--connect-timeout-ms", type=int, default=5000,
                   help="How long to keep trying the router at start (default 5000).")
    add_zenoh_options(p)


def run(args: argparse.Namespace) -> int:
    # the service (asyncio, Zenoh, torch: ~2 s of import) and the method registry's selectors:
    # paid by a learner that runs, not by `dorl --help`
    import asyncio
    import zenoh
    from dorl_runtime.coordinator.trainer import CHECKPOINT_FILE, CheckpointError
    from dorl_runtime.env.traffic.testbed import TestbedError
    from dorl_runtime.env.world import WorldError
    from dorl_runtime.learner.service import SWARM_SELECTOR, LearnerOptions, run_learner
    from dorl_runtime.methods.selectors import NamedSelector
    from dorl_runtime.policy.numpy_policy import PolicyFileError
    from dorl_runtime.cli.train import load_train_config

    if args.incarnation < 0:
        raise UserError(f"--incarnation {args.incarnation}: must be 0 (from the clock) or above")
    for name in ("buffer_mb", "close_after"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"--{name.replace('_', '-')} {value}: must be a positive number")
    cfg, learner = load_train_config(args)
    out = Path(args.out or f"runs/do-rl-seed{learner.seed}")
    resume = args.resume or (args.resume_if_present and (out / CHECKPOINT_FILE).is_file())
    if args.resume_if_present and not resume:
        _start_over(out)
    elif not resume and any((out / f).exists() for f in (CHECKPOINT_FILE, "train.csv")):
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    opts = LearnerOptions(
        swarm=args.swarm, zenoh=_zenoh_options(args), scenario=cfg, learner=learner, values=_values(cfg),
        selector=NamedSelector.of(SWARM_SELECTOR), out=out, resume=resume, mode=args.mode,
        buffer_bytes=int(args.buffer_mb * (1 << 20)), close_after_s=args.close_after,
        world_metrics=args.world_metrics, tensorboard=not args.no_tensorboard, incarnation=args.incarnation,
    )
    try:
        return asyncio.run(run_learner(opts))
    except (TestbedError, WorldError, CheckpointError, PolicyFileError) as err:
        raise UserError(str(err)) from None
    except zenoh.ZError as err:  # cannot reach the router, or refused by it
        raise UserError(f"learner: cannot join the swarm: {err}") from None


def _start_over(out: Path) -> None:
    """No checkpoint in `out`: the logs there are those of a learner that died while starting
    (before its first checkpoint), and a fresh start writes them again."""
    for name in ("train.csv", "eval.csv"):
        try:
            (out / name).unlink()
        except FileNotFoundError:
            pass
        except OSError as err:
            raise UserError(f"{out / name}: cannot start the run over ({err.strerror})") from None


def _values(cfg):
    # the testbed loader (numpy): only a learner that runs needs it
    from dorl_runtime.env.traffic.testbed import TestbedError, load_testbed

    try:
        return load_testbed(cfg.testbed).values
    except TestbedError as err:
        raise UserError(str(err)) from None


def _zenoh_options(args: argparse.Namespace):
    """The learner's Zenoh session options; UserError naming what is wrong."""
    # the Zenoh options: only a learner that runs needs them
    from dorl_runtime.agent.options import StartupError, client_options

    try:
        return client_options(args)
    except (StartupError, ValueError) as err:
        raise UserError(str(err)) from None
