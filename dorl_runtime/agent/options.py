"""Command-line options of an agent process, and the Zenoh options it shares with the router and
the trigger (`dorl router`, `dorl swarm run`).

They live here, below the CLI, so that `python -m dorl_runtime.agent` parses exactly the options
of `dorl agent` without loading the rest of the command line.
"""

from __future__ import annotations

import argparse
import os
import re
import socket

from dorl_runtime.agent.zconf import DEFAULT_LEASE_MS, Credentials, TlsFiles, ZenohOptions


class StartupError(Exception):
    """What was given cannot start the process (a bad value, a router that refuses it): one line, exit 2."""


# --- Zenoh: authentication, TLS, lease ----------------------------------------------------------


def add_zenoh_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("authentication (Zenoh user/password; TLS optional)")
    g.add_argument("--user", help="Swarm user name (or DORL_ZENOH_USER).")
    g.add_argument("--password", help="Swarm password (prefer --password-file or DORL_ZENOH_PASSWORD).")
    g.add_argument("--password-file", metavar="FILE", help="File holding the swarm password.")
    g.add_argument("--tls-ca", metavar="PEM", help="CA certificate for tls/ endpoints.")
    g.add_argument("--tls-cert", metavar="PEM", help="This router's TLS certificate.")
    g.add_argument("--tls-key", metavar="PEM", help="This router's TLS private key.")
    g.add_argument(
        "--lease-ms", type=int, default=DEFAULT_LEASE_MS,
        help="Zenoh link lease: a silent peer is declared gone after this long (default 1000).",
    )


def credentials_from_args(args: argparse.Namespace) -> Credentials | None:
    try:
        return Credentials.from_sources(args.user, args.password, args.password_file)
    except (ValueError, OSError) as err:
        raise StartupError(f"credentials: {err}") from None


def tls_from_args(args: argparse.Namespace) -> TlsFiles | None:
    if not args.tls_ca:
        if args.tls_cert or args.tls_key:
            raise StartupError("--tls-cert/--tls-key need --tls-ca")
        return None
    return TlsFiles(args.tls_ca, args.tls_cert, args.tls_key)


def client_options(args: argparse.Namespace) -> ZenohOptions:
    """The Zenoh client session of a swarm process (a drone, the world, the learner) from its
    --swarm, --connect, --lease-ms, --connect-timeout-ms and authentication options;
    StartupError or ValueError naming what is wrong."""
    # the key space: only a process that joins needs it, not `--help` (tests/test_cli.py)
    from dorl_runtime.agent.keys import check_name

    check_name("swarm name", args.swarm)
    return ZenohOptions(
        mode="client", connect=tuple(args.connect), lease_ms=args.lease_ms,
        credentials=credentials_from_args(args), tls=tls_from_args(args),
        connect_timeout_ms=args.connect_timeout_ms,
    )


# --- the agent ----------------------------------------------------------------------------------



def add_agent_options(p: argparse.ArgumentParser) -> None:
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
    p.add_argument("--dataset", metavar="DIR",
                   help="I-EPOS dataset folder; the agent reads only its own plans and the target "
                   "(an EPOS agent; without it, --method makes the agent a flying drone).")
    p.add_argument("--plans", type=int, default=None, help="Use at most this many plans.")
    p.add_argument("--target", metavar="FILE", help="Goal file, when the dataset folder has several.")
    p.add_argument("--incarnation", type=int, default=0,
                   help="Incarnation number for the liveliness token (default: from the clock).")
    p.add_argument("--epos-timeout", type=float, default=1.0,
                   help="Seconds an EPOS wait lasts before the core resends and reports a stall.")
    p.add_argument("--connect-timeout-ms", type=int, default=5000,
                   help="How long to keep trying the router at start (default 5000).")
    f = p.add_argument_group("a flying drone (DO-RL swarm: `dorl world` holds the traffic)")
    f.add_argument("--method", choices=("do-rl", "epos", "greedy"),
                   help="Fly as a drone with this method instead of serving a plan dataset.")
    f.add_argument("--config", "--scenario", dest="config", metavar="FILE",
                   help="Scenario configuration (.toml or .yaml), as the world's.")
    f.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="Override one scenario field (repeatable), as the world's.")
    f.add_argument("--policy", metavar="FILE", help="The policy .npz a do-rl drone flies.")
    f.add_argument("--sample", action="store_true",
                   help="Sample the policy's action (training) instead of taking the most likely one.")
    f.add_argument("--train", action="store_true",
                   help="do-rl, learning (`dorl learner` runs): no --policy; fetch the learner's newest weights "
                   "at start, fly the newest version held (sampling actions), send each period's transition "
                   "to the learner.")
    f.add_argument("--weights-timeout", type=float, default=60.0, metavar="S",
                   help="--train: bound on fetching the learner's weights at start, seconds (default 60).")
    f.add_argument("--run-timeout", type=float, default=60.0,
                   help="Bound on one EPOS run of a period, seconds (default 60).")
    f.add_argument("--sense-timeout", type=float, default=5.0,
                   help="Bound on one query to the world, seconds; asked again up to 12 times (default 5).")
    add_zenoh_options(p)


def check_agent_mode(args: argparse.Namespace) -> None:
    """An agent either serves a dataset or flies; say which options are missing or clash."""
    if args.method is None and args.dataset is None:
        raise StartupError("give --dataset DIR (an EPOS agent) or --method do-rl|epos|greedy (a flying drone)")
    if args.method is not None and args.dataset is not None:
        raise StartupError("--dataset and --method exclude each other: an agent serves a dataset or flies")
    if args.train and args.method != "do-rl":
        raise StartupError("--train is for --method do-rl (a drone that learns its policy)")
    if args.train and args.policy:
        raise StartupError("--train and --policy exclude each other: a learning drone flies the learner's weights")
    if args.method == "do-rl" and not args.policy and not args.train:
        raise StartupError("--method do-rl needs --policy FILE (the policy .npz the drone flies), or --train")
    if not args.weights_timeout > 0:
        raise StartupError(f"--weights-timeout {args.weights_timeout}: must be a positive number of seconds")
    if args.method is None and (args.config or args.overrides or args.policy):
        raise StartupError("--config, --set and --policy are for a flying drone (--method)")


def resolve_id(text: str, offset: int = 0) -> int:
    if text == "auto":
        found = _auto_id()
        if found is None:
            raise StartupError("--id auto: no DORL_AGENT_ID and no number at the end of the host name")
        text = str(int(found) + offset)
    if not text.isdigit() or len(text) > 9:
        raise StartupError(f"--id {text!r}: must be a non-negative integer below 10^9 (or 'auto')")
    return int(text)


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
