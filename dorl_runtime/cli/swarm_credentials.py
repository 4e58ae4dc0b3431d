"""`dorl swarm credentials`: every role's Zenoh user and password for a swarm run by hand (bare
machines, containers), and the router's dictionary that enforces them (agent/roles.py)."""

from __future__ import annotations

import argparse
import json
import secrets
import sys
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def add_credentials_parser(ssub) -> None:
    p = ssub.add_parser(
        "credentials",
        help="Write each role's password (agent-<id>, world, learner, orchestrator) and the router's "
        "dictionary for `dorl router --auth-file F --roles SWARM`.",
    )
    p.add_argument("--swarm", default="default", help="Swarm name (the processes' --swarm).")
    p.add_argument("--agents", type=int, required=True, help="Agents (drones) 0..N-1.")
    p.add_argument("--out", required=True, metavar="DIR", help="Folder to write into (created; files 0600).")
    p.add_argument("--secret-file", metavar="FILE",
                   help="The swarm's secret (default: a new random one, written to DIR/operator.password).")
    p.add_argument("--router", action="append", default=[], metavar="NAME",
                   help="A router of another site that logs in as router-NAME (repeatable).")
    p.add_argument("--json", action="store_true", help="Print the files written as one JSON object.")
    p.set_defaults(func=run_credentials)


def run_credentials(args: argparse.Namespace) -> int:
    # the roles module loads Zenoh's config module: paid by this command, not by --help
    from dorl_runtime.agent.keys import check_name
    from dorl_runtime.agent.roles import role_password, swarm_users, write_dictionary
    from dorl_runtime.agent.zconf import Credentials

    try:
        check_name("--swarm", args.swarm)
        for r in args.router:
            check_name("--router", r)
    except ValueError as err:
        raise UserError(str(err)) from None
    if not 1 <= args.agents <= 100_000:
        raise UserError(f"--agents {args.agents}: must be between 1 and 100000")
    if args.secret_file is not None:
        try:
            secret = Path(args.secret_file).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as err:
            raise UserError(f"--secret-file {args.secret_file}: {err}") from None
        if len(secret) < 16 or ":" in secret or "\n" in secret:
            raise UserError(f"--secret-file {args.secret_file}: the secret must be one line of at least "
                            "16 characters without ':'")
    else:
        secret = secrets.token_urlsafe(24)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as err:
        raise UserError(f"--out {out}: {err}") from None
    operator = Credentials("operator", secret)
    users = swarm_users(range(args.agents), routers=args.router)
    written = {"dictionary": str(write_dictionary(out / "users.txt", operator, args.swarm, users))}
    for user in users + ["operator"]:
        path = out / f"{user}.password"
        path.touch(mode=0o600)
        path.write_text((secret if user == "operator" else role_password(secret, args.swarm, user)) + "\n",
                        encoding="utf-8")
        written[user] = str(path)
    if args.json:
        json.dump({"swarm": args.swarm, "files": written}, sys.stdout)
        print()
    else:
        print(f"router:  dorl router --auth-file {written['dictionary']} --roles {args.swarm} ...")
        print(f"agent k: dorl agent --id k --user agent-k --password-file {out}/agent-k.password ...")
        print(f"world, learner, orchestrator: --user NAME --password-file {out}/NAME.password; "
              f"an operator's `dorl swarm run`: --user operator --password-file {out}/operator.password")
    return 0
