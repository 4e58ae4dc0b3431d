"""`dorl agent`: one drone agent process that joins a swarm through a Zenoh router.

The options (`agent/options.py`) and the process (`agent/main.py`) live in the agent package,
which `python -m dorl_runtime.agent` runs without the rest of the CLI; this is the same agent
as a sub-command.
"""

from __future__ import annotations

import argparse

from dorl_runtime.agent.options import AGENT_HELP, StartupError, add_agent_options
from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help=AGENT_HELP)
    add_agent_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # the agent process (asyncio, Zenoh session, EPOS core): ~100 ms of import every `dorl` would pay
    from dorl_runtime.agent.main import run as run_agent_process

    try:
        return run_agent_process(args)
    except StartupError as err:
        raise UserError(str(err)) from None
