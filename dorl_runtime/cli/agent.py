"""`dorl agent`: one drone agent process that joins a swarm through a Zenoh router.

The options (`agent/options.py`) and the process (`agent/command_line.py`) live in the agent package,
which `python -m dorl_runtime.agent` runs without the rest of the CLI; this is the same agent
as a sub-command.
"""

from __future__ import annotations

import argparse

from dorl_runtime.cli.errors import UserError
from dorl_runtime.agent import AGENT_HELP


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help=AGENT_HELP, options=_add_options)
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    # agent/options.py loads agent/zconf.py and Zenoh (~35 ms): paid by `dorl agent`, not by `dorl --help`
    from dorl_runtime.agent.options import add_agent_options

    add_agent_options(p)


def run(args: argparse.Namespace) -> int:
    # the agent process (asyncio, Zenoh session, EPOS core): ~100 ms of import every `dorl` would pay
    from dorl_runtime.agent.command_line import run as run_agent_process
    from dorl_runtime.agent.options import StartupError

    try:
        return run_agent_process(args)
    except StartupError as err:
        raise UserError(str(err)) from None
