"""Entry point of the `dorl` console script."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from dorl_runtime.cli.errors import UserError
from dorl_runtime.config import ConfigError
from dorl_runtime.logs import configure_logging, get_logger


def build_parser() -> argparse.ArgumentParser:
    from dorl_runtime.cli import config_cmd, demo, traffic

    parser = argparse.ArgumentParser(
        prog="dorl", description="DO-RL drone swarm runtime: testbeds, EPOS, swarms and learning."
    )
    parser.add_argument("--log-json", action="store_true", help="Write logs as JSON lines.")
    parser.add_argument("--log-level", default="info", help="debug, info, warning or error.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (demo, traffic, config_cmd):
        module.register(sub)
    try:
        from dorl_runtime.cli import epos as epos_cmd
    except ImportError:  # the EPOS commands arrive with dorl_runtime.epos
        epos_cmd = None
    if epos_cmd is not None:
        epos_cmd.register(sub)
    from dorl_runtime.cli import agent as agent_cmd, router as router_cmd, swarm as swarm_cmd

    for module in (router_cmd, agent_cmd, swarm_cmd):
        module.register(sub)
    from dorl_runtime.coordinator import mappo as _mappo  # noqa: F401  (registers the mappo method)
    from dorl_runtime.cli import evaluate as evaluate_cmd, train as train_cmd
    for module in (train_cmd, evaluate_cmd):
        module.register(sub)
    from dorl_runtime.cli import experiment as experiment_cmd
    experiment_cmd.register(sub)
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
