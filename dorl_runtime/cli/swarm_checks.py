"""What the swarm commands (`swarm up`, `swarm run`, `swarm fly`) check and set up alike."""

from __future__ import annotations

import math
import os
import signal
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def check_timing(args, seconds: tuple[str, ...]) -> None:
    """The given seconds options positive and finite, and --lease-ms a usable Zenoh lease."""
    for name in seconds:
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"--{name.replace('_', '-')} {value}: must be a positive number of seconds")
    if args.lease_ms < 100:
        raise UserError(f"--lease-ms {args.lease_ms}: must be >= 100 (a Zenoh lease in milliseconds)")


def check_log_dir(log_dir: str | None) -> None:
    if log_dir is None:
        return
    if not Path(log_dir).is_dir():
        raise UserError(f"--log-dir {log_dir}: no such folder (create it first)")
    if not os.access(log_dir, os.W_OK | os.X_OK):
        raise UserError(f"--log-dir {log_dir}: not writable")


def read_fault_plan(path: str, agents: list, check=None, flying: bool = False):
    """A --faults plan, read and checked (`check(plan)` may raise FaultPlanError too) before
    anything starts; every problem one UserError naming the file."""
    # the plan reader (it brings the orchestrator's fault modules): paid by --faults only
    from dorl_runtime.swarm.faults import FaultPlanError, load_plan

    try:
        plan = load_plan(path, agents, flying=flying)
        if check is not None:
            check(plan)
    except FaultPlanError as err:
        raise UserError(str(err)) from None
    except UnicodeDecodeError as err:
        raise UserError(f"{path}: not UTF-8 text (byte 0x{err.object[err.start]:02x} at offset {err.start})") from None
    return plan


def stop_on_signals() -> None:
    # Ctrl-C and SIGTERM both stop the swarm cleanly, even when this process was started
    # with SIGINT ignored (a background job of a non-interactive shell inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)


def _terminate(signum, frame):
    raise KeyboardInterrupt
