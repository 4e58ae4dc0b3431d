"""`dorl agent`: one drone agent process that joins a swarm through a Zenoh router."""

from __future__ import annotations

import argparse
import os
import re
import socket

from dorl_runtime.cli.zenoh_opts import add_auth_options, credentials_from_args, tls_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agent", help="Run one agent process (one drone) of a swarm.")
    p.add_argument(
        "--id", required=True,
        help="Agent id: a non-negative integer (its dataset file agent_<id>.plans), or 'auto': "
        "$DORL_AGENT_ID, else the trailing number of the host name (Kubernetes StatefulSet pods "
        "name-0, name-1, ...), else of the name the host's address resolves to (Compose replicas "
        "project-agent-1, -2, ...).",
    )
    p.add_argument("--id-offset", type=int, default=0,
                   help="Added to an 'auto' id (Compose numbers replicas from 1: use -1).")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="Router endpoint, e.g. tcp/router:7447 (repeatable for several routers).")
    p.add_argument("--swarm", default="default", help="Swarm name: the key prefix dorl/<swarm>/.")
    p.add_argument("--dataset", required=True, metavar="DIR",
                   help="I-EPOS dataset folder; the agent reads only its own plans and the target.")
    p.add_argument("--plans", type=int, default=None, help="Use at most this many plans.")
    p.add_argument("--target", metavar="FILE", help="Goal file, when the dataset folder has several.")
    p.add_argument("--incarnation", type=int, default=0,
                   help="Incarnation number for the liveliness token (default: from the clock).")
    p.add_argument("--epos-timeout", type=float, default=1.0,
                   help="Seconds an EPOS wait lasts before the core resends and reports a stall.")
    p.add_argument("--connect-timeout-ms", type=int, default=5000,
                   help="How long to keep trying the router at start (default 5000).")
    add_auth_options(p)
    p.set_defaults(func=run)


def _auto_id() -> str | None:
    if os.environ.get("DORL_AGENT_ID", "").isdigit():
        return os.environ["DORL_AGENT_ID"]
    host = os.environ.get("HOSTNAME") or socket.gethostname()
    m = re.search(r"-(\d+)$", host)
    if m:
        return m.group(1)
    try:  # Compose: the container's address resolves to <project>-<service>-<index>.<network>
        name = socket.gethostbyaddr(socket.gethostbyname(host))[0].split(".")[0]
    except OSError:
        return None
    m = re.search(r"-(\d+)$", name)
    return m.group(1) if m else None


def _user_error(message: str) -> Exception:
    # Imported only on the error path: dorl_runtime.cli.main pulls in the scenario
    # configuration (pydantic, yaml), which an agent process does not need (memory).
    from dorl_runtime.cli.errors import UserError

    return UserError(message)


def resolve_id(text: str, offset: int = 0) -> int:
    if text == "auto":
        found = _auto_id()
        if found is None:
            raise _user_error("--id auto: no DORL_AGENT_ID and no number at the end of the host name")
        text = str(int(found) + offset)
    if not text.isdigit() or len(text) > 9:
        raise _user_error(f"--id {text!r}: must be a non-negative integer below 10^9 (or 'auto')")
    return int(text)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from dorl_runtime.agent.keys import check_name
    from dorl_runtime.agent.process import AgentOptions, run_agent
    from dorl_runtime.agent.runtime import AgentData
    from dorl_runtime.agent.zconf import ZenohOptions

    agent = resolve_id(args.id, args.id_offset)
    try:
        check_name("swarm name", args.swarm)
        zopts = ZenohOptions(
            mode="client", connect=tuple(args.connect), lease_ms=args.lease_ms,
            credentials=credentials_from_args(args), tls=tls_from_args(args),
            connect_timeout_ms=args.connect_timeout_ms,
        )
        data = AgentData.from_dataset(args.dataset, agent, args.plans, args.target)
    except (ValueError, OSError) as err:  # DatasetError is a ValueError
        raise _user_error(str(err)) from None
    opts = AgentOptions(
        agent=agent, swarm=args.swarm, zenoh=zopts, dataset=args.dataset, max_plans=args.plans,
        incarnation=args.incarnation, epos_timeout_s=args.epos_timeout,
    )
    try:
        return asyncio.run(run_agent(opts, data))
    except Exception as err:
        if type(err).__name__ == "ZError":  # cannot reach the router, or refused by it
            raise _user_error(f"agent {agent}: cannot join the swarm: {err}") from None
        raise


def standalone_parser() -> argparse.ArgumentParser:
    """The parser of `python -m dorl_runtime.agent`: `dorl agent`'s options alone."""
    parser = argparse.ArgumentParser(prog="python -m dorl_runtime.agent")
    parser.add_argument("--log-json", action="store_true")
    parser.add_argument("--log-level", default="info")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    return parser


def main_standalone(argv=None) -> int:
    """`python -m dorl_runtime.agent ...`: the agent without the rest of the CLI (smaller RSS)."""
    import sys

    from dorl_runtime.logs import configure_logging

    args = standalone_parser().parse_args(["agent", *(sys.argv[1:] if argv is None else argv)])
    configure_logging(args.log_json, args.log_level)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as err:
        if type(err).__name__ in ("UserError", "ConfigError"):
            print(f"dorl agent: error: {err}", file=sys.stderr)
            return 2
        raise
