"""Entry point of the `dorl` console script.

Every command module is imported here to register its sub-command: its name and one-line help,
with its options deferred until the command is used (cli/lazy.py). A command module imports only
argparse-level things at its top and keeps what is slow to import (pydantic, numpy, rich, zenoh,
torch, matplotlib) inside its `run`, so `dorl --help` and `dorl CMD --help` stay fast
(benchmarks/bench_cli.py measures them).
"""

from __future__ import annotations

import argparse
import atexit
import os
import sys
import threading
from collections.abc import Sequence

from dorl_runtime.cli import (
    agent,
    config_cmd,
    demo,
    epos,
    evaluate,
    experiment,
    learner,
    router,
    swarm,
    traffic,
    train,
    world,
)
from dorl_runtime.cli.errors import UserError
from dorl_runtime.cli.lazy import CommandParser

# the order `dorl --help` lists the commands in
COMMANDS = (demo, traffic, config_cmd, epos, router, agent, world, learner, swarm, train, evaluate, experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dorl", description="DO-RL drone swarm runtime: testbeds, EPOS, swarms and learning."
    )
    parser.add_argument("--log-json", action="store_true", help="Write logs as JSON lines.")
    parser.add_argument("--log-level", default="info", help="debug, info, warning or error.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=CommandParser)
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # structlog: ~0.1 s of import, paid once a command runs, not by --help
    from dorl_runtime.logs import configure_logging, get_logger

    configure_logging(args.log_json, args.log_level)
    try:
        return int(args.func(args) or 0)
    except (UserError, *_config_errors()) as err:  # evaluated only once something was raised
        print(f"dorl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        get_logger("dorl").warning("interrupted")
        return 130


def entry() -> None:
    """The `dorl` process: `main`, then exit. A process that imported torch leaves without the
    interpreter's module teardown, which costs about 0.75 s of CPU there (torch's thousands of
    objects freed one by one) and delays every `dorl train` and learner's exit by as much; the
    exit handlers still run first (logs flushed, worker processes joined, temporary folders
    removed). Not for in-process callers of `main`: it ends the process."""
    code = main()
    if "torch" in sys.modules and not any(t.is_alive() and not t.daemon for t in threading.enumerate()
                                          if t is not threading.main_thread()):
        atexit._run_exitfuncs()
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (OSError, ValueError):  # a closed or broken pipe: the exit status still tells
            pass
        os._exit(code)
    sys.exit(code)


def _config_errors() -> tuple[type[Exception], ...]:
    """config.py's ConfigError where the command loaded config.py (only then can one be raised):
    the commands that never read a scenario (agent, router, swarm) do not pay its pydantic (~0.25 s)."""
    config = sys.modules.get("dorl_runtime.config")
    return (config.ConfigError,) if config is not None else ()


if __name__ == "__main__":
    entry()
