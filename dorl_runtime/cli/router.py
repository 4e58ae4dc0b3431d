"""`dorl router`: a Zenoh router run through the Python binding."""

from __future__ import annotations

import argparse
import ipaddress
import signal
import tempfile
import threading
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="Run a Zenoh router for a swarm (agents connect to it).", options=_add_options)
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    # agent/options.py loads agent/zconf.py and Zenoh (~35 ms): paid by `dorl router`, not by `dorl --help`
    from dorl_runtime.agent.options import add_zenoh_options

    p.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default tcp/0.0.0.0:7447 with "
        "credentials, tcp/127.0.0.1:7447 without).",
    )
    p.add_argument(
        "--allow-open", action="store_true",
        help="Without credentials, accept anyone on a --listen address other than loopback "
        "(refused otherwise: an open router is loopback-only unless asked).",
    )
    p.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT",
        help="Another router to join (multi-machine swarms; repeatable).",
    )
    p.add_argument(
        "--auth-file", metavar="FILE",
        help="Dictionary of accepted `user:password` lines; by default the --user/--password pair.",
    )
    p.add_argument(
        "--roles", metavar="SWARM",
        help="Enforce swarm SWARM's roles (needs --auth-file): each user of the dictionary may put, "
        "declare and query only what its role does (agent-<id>, world, learner, orchestrator, "
        "router-<name>; any other user has the orchestrator's rights). See docs/swarm.md, Security.",
    )
    p.add_argument(
        "--trust-interface", action="append", default=[], metavar="IFACE",
        help="With --roles: links on this network interface get a router's rights (the link to "
        "another site's router; repeatable).",
    )
    add_zenoh_options(p)


def _loopback(endpoint: str) -> bool:
    """Whether an endpoint (tcp/HOST:PORT, ...) is reachable from this machine only."""
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = rest.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def run(args: argparse.Namespace) -> int:
    # Zenoh and structlog: imported by the router itself, not by every `dorl --help`
    import zenoh
    from dorl_runtime.agent.options import StartupError, credentials_from_args, tls_from_args
    from dorl_runtime.agent.zconf import ZenohOptions, open_session
    from dorl_runtime.logs import get_logger

    log = get_logger("dorl.router")
    try:
        creds = credentials_from_args(args)
        tls = tls_from_args(args)
    except StartupError as err:
        raise UserError(str(err)) from None
    tmp = None
    dictionary = args.auth_file
    if dictionary is not None and not Path(dictionary).is_file():
        raise UserError(f"--auth-file {dictionary}: no such file")
    if dictionary is None and creds is not None:
        tmp = tempfile.TemporaryDirectory(prefix="dorl-router-")
        dictionary = str(creds.write_dictionary(Path(tmp.name) / "users.txt"))
    acl = None
    if args.roles is not None:
        from dorl_runtime.agent.roles import access_control, dictionary_users  # only a role-enforcing router

        if args.auth_file is None:
            raise UserError("--roles needs --auth-file: the users whose roles the router enforces")
        try:
            acl = access_control(args.roles, dictionary_users(args.auth_file), args.trust_interface)
        except (ValueError, OSError, UnicodeDecodeError) as err:
            raise UserError(f"--roles: {err}") from None
    if args.trust_interface and args.roles is None:
        raise UserError("--trust-interface is for a router that enforces roles (--roles)")
    listen = args.listen or (["tcp/0.0.0.0:7447"] if dictionary is not None else ["tcp/127.0.0.1:7447"])
    if dictionary is None and not args.allow_open:
        exposed = [ep for ep in listen if not _loopback(ep)]
        if exposed:
            raise UserError(f"--listen {exposed[0]}: a router without credentials (--user/--password or "
                            "DORL_ZENOH_USER/DORL_ZENOH_PASSWORD) would accept anyone there; give credentials, "
                            "listen on 127.0.0.1, or pass --allow-open")
    try:
        opts = ZenohOptions(
            mode="router", listen=tuple(listen),
            connect=tuple(args.connect), lease_ms=args.lease_ms, credentials=creds,
            dictionary_file=dictionary, tls=tls, access_control=acl,
        )
    except ValueError as err:
        raise UserError(str(err)) from None

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with open_session(opts) as session:
            if tmp is not None:  # zenoh has read the dictionary: do not leave it on disk
                tmp.cleanup()
                tmp = None
            # One line on stdout says the router is up: orchestrators wait for it.
            print(f"dorl-router ready zid={session.zid()} listen={','.join(opts.listen)}", flush=True)
            log.info("router up", zid=str(session.zid()), listen=opts.listen, auth=dictionary is not None,
                     roles=args.roles)
            if dictionary is None and args.allow_open:
                log.warning("open router: no credentials, anyone who reaches it can join", listen=opts.listen)
            stop.wait()
    except zenoh.ZError as err:  # port taken, bad endpoint, bad TLS files
        raise UserError(f"router could not start: {err}") from None
    finally:
        if tmp is not None:
            tmp.cleanup()
    log.info("router stopped")
    return 0
