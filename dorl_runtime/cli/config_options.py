"""Options shared by the sub-commands that take a scenario configuration."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dorl_runtime.config import ScenarioConfig


def add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="Scenario configuration (.toml or .yaml).")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="Override one configuration field, e.g. --set drones=32 --set grid.rows=10 (repeatable).",
    )


def config_from_args(args: argparse.Namespace, **direct: object) -> ScenarioConfig:
    """File, then --set overrides, then the sub-command's own flags (those not None)."""
    # config.py's pydantic: ~0.25 s of import, paid when a command reads its scenario, not by --help
    from dorl_runtime.config import apply_overrides, load_config

    cfg = load_config(getattr(args, "config", None))
    overrides = list(getattr(args, "overrides", []) or [])
    overrides += [f"{k}={v}" for k, v in direct.items() if v is not None]
    return apply_overrides(cfg, overrides) if overrides else cfg
