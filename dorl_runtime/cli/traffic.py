"""`dorl traffic build|info`: build a traffic testbed from SUMO, or describe one."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("traffic", help="Build or inspect traffic testbeds (required sensing values).")
    tsub = p.add_subparsers(dest="traffic_command", required=True, metavar="ACTION")
    info = tsub.add_parser("info", help="Describe a testbed: FILE, or 'dense' / 'sparse' (shipped).")
    info.add_argument("testbed", help="Path to a testbed .npz, or dense / sparse.")
    info.add_argument("--json", action="store_true", help="Print one JSON object.")
    info.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    from dorl_runtime.cli.main import UserError

    raise UserError(f"traffic info: testbed {args.testbed!r} is not available yet")
