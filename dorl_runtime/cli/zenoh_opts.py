"""Zenoh command-line options shared by `dorl router`, `dorl agent` and `dorl swarm up`."""

from __future__ import annotations

import argparse

from dorl_runtime.agent.zconf import DEFAULT_LEASE_MS, Credentials, TlsFiles


def add_auth_options(p: argparse.ArgumentParser) -> None:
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
        from dorl_runtime.cli.errors import UserError  # only on the error path (agent memory)

        raise UserError(f"credentials: {err}") from None


def tls_from_args(args: argparse.Namespace) -> TlsFiles | None:
    if not args.tls_ca:
        if args.tls_cert or args.tls_key:
            from dorl_runtime.cli.errors import UserError

            raise UserError("--tls-cert/--tls-key need --tls-ca")
        return None
    return TlsFiles(args.tls_ca, args.tls_cert, args.tls_key)
