"""`dorl world`: the world service of a simulated swarm (dorl_runtime/world/service.py).

It loads the scenario and the testbed the way `dorl evaluate` does (cli/config_options.py), joins
the swarm's router as a client and serves until a stop command or SIGTERM. With `--state FILE`
it keeps its state there as it goes and, started again on the same file, resumes the episode.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from dorl_runtime.cli.config_options import add_config_options, config_from_args
from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "world", help="Run the world service of a simulated swarm (true traffic, sensor readings, ground truth).",
        options=_add_options,
    )
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    # agent/options.py loads agent/zconf.py and Zenoh (~35 ms): paid by `dorl world`, not by `dorl --help`
    from dorl_runtime.agent.options import add_zenoh_options

    p.description = (
        "Holds the true traffic of a testbed split, starts the episodes the orchestrator asks for "
        "(on dorl/<swarm>/world/ctl), answers each drone's flight with the readings of its own "
        "cell-minutes only, and reports the ground-truth metrics `dorl evaluate` would report. "
        "A real swarm has no world service: its drones read the street."
    )
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="Router endpoint, e.g. tcp/router:7447 (repeatable for several routers).")
    p.add_argument("--swarm", default="default", help="Swarm name: the key prefix dorl/<swarm>/.")
    p.add_argument("--testbed", default=None, help="dense, sparse or an .npz path (default dense).")
    p.add_argument("--scenario", dest="config", metavar="FILE", help="Same as --config.")
    p.add_argument("--split", choices=("eval", "train"), default=None,
                   help="Which split episodes fly (default: the scenario's, eval).")
    p.add_argument("--period-timeout", type=float, default=10.0, metavar="S",
                   help="Seconds after a period's first flight before it closes without the drones "
                   "that have not flown (default 10).")
    p.add_argument("--state", metavar="FILE", default=None,
                   help="Keep the world's state in FILE (JSON: the episode, its seed and every flight; "
                   "written atomically at each episode start and period close, each flight appended to "
                   "FILE.flights before its reply). Started with an existing FILE, the world resumes "
                   "that episode where it was: the drones ask again and the period goes on.")
    p.add_argument("--incarnation", type=int, default=0,
                   help="Incarnation number of the liveliness token (default: from the clock).")
    p.add_argument("--connect-timeout-ms", type=int, default=5000,
                   help="How long to keep trying the router at start (default 5000).")
    add_config_options(p)
    add_zenoh_options(p)


def run(args: argparse.Namespace) -> int:
    # the service (asyncio, Zenoh, numpy, the world model): ~0.5 s that `dorl --help` need not pay
    import asyncio
    import zenoh
    from dorl_runtime.env.world import WorldError
    from dorl_runtime.world.service import run_world

    opts = _options(args)
    try:
        return asyncio.run(run_world(opts))
    except WorldError as err:  # the scenario and the testbed do not fit together
        raise UserError(str(err)) from None
    except zenoh.ZError as err:  # cannot reach the router, or refused by it
        raise UserError(f"world: cannot join the swarm: {err}") from None


def _options(args: argparse.Namespace):
    """WorldOptions from the command line; UserError naming what is wrong."""
    # the Zenoh options, the testbed loader and the service's options: only a run needs them
    from dorl_runtime.agent.options import StartupError, client_options
    from dorl_runtime.env.traffic.testbed import load_testbed
    from dorl_runtime.world.service import WorldOptions

    if args.incarnation < 0:
        raise UserError(f"--incarnation {args.incarnation}: must be 0 (from the clock) or above")
    if args.state is not None:
        _check_state_path(Path(args.state))
    cfg = config_from_args(args, testbed=args.testbed, split=args.split)
    try:
        zopts = client_options(args)
        values = load_testbed(cfg.testbed).values
        return WorldOptions(args.swarm, zopts, cfg, values, period_timeout_s=args.period_timeout,
                            incarnation=args.incarnation, state=args.state)
    except StartupError as err:
        raise UserError(str(err)) from None
    except ValueError as err:  # a bad name, endpoint, lease or timeout; TestbedError is one too
        raise UserError(str(err)) from None


def _check_state_path(path: Path) -> None:
    folder = path.parent
    if path.is_dir():
        raise UserError(f"--state {path}: is a folder; name a file in it")
    if not folder.is_dir():
        raise UserError(f"--state {path}: no folder {folder} (create it first)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"--state {path}: cannot write in {folder}")
