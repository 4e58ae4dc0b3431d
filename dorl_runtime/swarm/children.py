"""Child processes that can never outlive the swarm that started them.

Every child runs in its own process group (so a signal reaches all of it) and carries
PR_SET_PDEATHSIG = SIGKILL, so even a SIGKILLed orchestrator leaves no orphan behind. `Children`
is a context manager: leaving it — normally, on an exception or on Ctrl-C — terminates every
child (SIGTERM, then SIGKILL after a grace period) and reaps it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

_PR_SET_PDEATHSIG = 1


def _child_setup() -> None:
    # Runs in the child between fork and exec: own process group, die with the parent.
    os.setpgid(0, 0)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except OSError:
        pass


def dorl_command(*args: str) -> list[str]:
    """`dorl ARGS...` with this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "dorl_runtime", *args]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    started: float = field(default_factory=time.monotonic)
    frozen: bool = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        """Signal the child's whole process group; a child already gone is not an error."""
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        self.proc.wait()

    def freeze(self) -> None:
        self.signal(signal.SIGSTOP)
        self.frozen = True

    def unfreeze(self) -> None:
        self.signal(signal.SIGCONT)
        self.frozen = False


class Children:
    """The set of processes one swarm started; stops them all on exit."""

    def __init__(self, log_dir: str | None = None, grace_s: float = 3.0) -> None:
        self.log_dir = log_dir
        self.grace_s = grace_s
        self._children: dict[str, Child] = {}
        self._lock = threading.Lock()

    def spawn(
        self, name: str, argv: Sequence[str], *, env: dict | None = None, stdout=None,
        netns: str | None = None,
    ) -> Child:
        if netns is not None:
            argv = ["ip", "netns", "exec", netns, *argv]
        err = subprocess.DEVNULL
        if self.log_dir is not None:
            err = open(os.path.join(self.log_dir, f"{name}.log"), "ab")
        try:
            proc = subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=stdout or err, stderr=err,
                env=env, preexec_fn=_child_setup, close_fds=True,
            )
        finally:
            if err is not subprocess.DEVNULL:
                err.close()
        child = Child(name, proc)
        with self._lock:
            old = self._children.get(name)
            if old is not None and old.alive():
                old.kill()
            self._children[name] = child
        return child

    def __getitem__(self, name: str) -> Child:
        return self._children[name]

    def get(self, name: str) -> Child | None:
        return self._children.get(name)

    def all(self) -> list[Child]:
        with self._lock:
            return list(self._children.values())

    def stop_all(self) -> None:
        children = self.all()
        for c in children:
            if c.alive():
                if c.frozen:
                    c.unfreeze()  # a stopped process cannot act on SIGTERM
                c.signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for c in children:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.signal(signal.SIGKILL)
                c.proc.wait()
        # Grandchildren share the group: make sure nothing of any group is left.
        for c in children:
            c.signal(signal.SIGKILL)

    def __enter__(self) -> "Children":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
