"""`dorl config show|check`: list every configuration field, or validate a file."""

from __future__ import annotations

import argparse
import json

from dorl_runtime.cli.config_options import add_config_options, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="Show every configuration field, or check a file.", options=_add_options)
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["show", "check"], help="show: fields and defaults; check: validate.")
    p.add_argument("--json", action="store_true", help="Print the resolved configuration as JSON.")
    add_config_options(p)


def run(args: argparse.Namespace) -> int:
    # config.py's pydantic: ~0.25 s of import, paid by this command, not by every `dorl --help`
    from dorl_runtime.config import describe_fields

    cfg = config_from_args(args)
    if args.json or args.action == "check":
        print(json.dumps(cfg.model_dump(mode="json"), indent=2))
        return 0
    for name, default, desc in describe_fields():
        print(f"{name:28s} {default:>12s}  {desc}")
    return 0
