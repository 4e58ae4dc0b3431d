"""What the swarm commands (`swarm up`, `swarm run`, `swarm fly`) check and set up alike."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from dorl_runtime.cli.errors import UserError


def check_log_dir(log_dir: str | None) -> None:
    if log_dir is None:
        return
    if not Path(log_dir).is_dir():
        raise UserError(f"--log-dir {log_dir}: no such folder (create it first)")
    if not os.access(log_dir, os.W_OK | os.X_OK):
        raise UserError(f"--log-dir {log_dir}: not writable")


def stop_on_signals() -> None:
    # Ctrl-C and SIGTERM both stop the swarm cleanly, even when this process was started
    # with SIGINT ignored (a background job of a non-interactive shell inherits that).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _terminate)


def _terminate(signum, frame):
    raise KeyboardInterrupt
