"""Entry point of the `dorl` console script.

Every command module is imported here to register its sub-command; each keeps what is slow to
import (torch, zenoh, scipy, matplotlib) inside its `run`, so `dorl --help` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from dorl_runtime.cli import (
    agent,
    config_cmd,
    demo,
    epos,
    evaluate,
    experiment,
    router,
    swarm,
    traffic,
    train,
)
from dorl_runtime.cli.errors import UserError
from dorl_runtime.config import ConfigError
from dorl_runtime.logs import configure_logging, get_logger

# the order `dorl --help` lists the commands in
COMMANDS = (demo, traffic, config_cmd, epos, router, agent, swarm, train, evaluate, experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dorl", description="DO-RL drone swarm runtime: testbeds, EPOS, swarms and learning."
    )
    parser.add_argument("--log-json", action="store_true", help="Write logs as JSON lines.")
    parser.add_argument("--log-level", default="info", help="debug, info, warning or error.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_json, args.log_level)
    try:
        return int(args.func(args) or 0)
    except (UserError, ConfigError) as err:
        print(f"dorl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        get_logger("dorl").warning("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
