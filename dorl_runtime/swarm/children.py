"""Child processes that can never outlive the swarm that started them.

Every child runs in its own process group (so a signal reaches all of it) and carries
PR_SET_PDEATHSIG = SIGKILL, so even a SIGKILLed orchestrator leaves no orphan behind. `Children`
is a context manager: leaving it — normally, on an exception or on Ctrl-C — terminates every
child (SIGTERM, then SIGKILL after a grace period) and reaps it.

Agents may come from a fork server (swarm/forkserver.py) instead of fork + exec: it has loaded
what an agent imports once, so each agent starts without paying for it. `start_forkserver`
starts it (before this process opens any Zenoh session); `spawn(..., fork=True)` forks through
it when it is ready and spawns as before when it is not (DORL_FORKSERVER=0, no fork on this
platform, it failed to start or died). Either way the child is its own process group with
PR_SET_PDEATHSIG, and `Child.proc` has the same poll/wait/pid.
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

from dorl_runtime.swarm.forkserver import ForkedProcess, ForkServer, ForkServerError, SpawnRequest, agent_argv_prefix, forkable

_PR_SET_PDEATHSIG = 1
FORKSERVER_ENV = "DORL_FORKSERVER"  # "0": every agent by fork + exec, as before the fork server


def forkserver_enabled() -> bool:
    return os.environ.get(FORKSERVER_ENV, "1").strip().lower() not in ("0", "no", "off", "false")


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


def agent_command(*args: str) -> list[str]:
    """`python -m dorl_runtime.agent ARGS...`: the lean agent entry point, which the fork server
    also runs."""
    return [*agent_argv_prefix(), *args]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | ForkedProcess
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
        self.forkserver: ForkServer | None = None
        self.forkserver_error: str | None = None  # why agents are spawned, not forked
        self.forkserver_timeout_s = 60.0
        self.forked = 0  # children that came from the fork server

    # --- the fork server ------------------------------------------------------------------------

    def start_forkserver(self, env: dict | None = None, ready_timeout_s: float = 60.0) -> bool:
        """Start the fork server, unless DORL_FORKSERVER=0; call it from the main thread (its
        PR_SET_PDEATHSIG follows the starting thread) before this process opens a Zenoh session.
        Returns at once (its imports run meanwhile); False when agents will be spawned instead."""
        if self.forkserver is not None:
            return True
        if not forkserver_enabled():
            self.forkserver_error = f"{FORKSERVER_ENV}=0"
            return False
        self.forkserver_timeout_s = ready_timeout_s
        log = None if self.log_dir is None else os.path.join(self.log_dir, "forkserver.log")
        try:
            self.forkserver = ForkServer.start(env, log, preexec_fn=_child_setup)
        except ForkServerError as err:
            self.forkserver_error = str(err)
            return False
        return True

    def wait_forkserver(self, timeout: float | None = None) -> bool:
        """Until the fork server is ready (True) or cannot serve (False); bounded by `timeout`
        (default: `start_forkserver`'s). Blocks: from a loop, run it in a thread."""
        server = self.forkserver
        if server is None:
            return False
        if server.usable:
            return True
        if not server.wait_ready(self.forkserver_timeout_s if timeout is None else timeout):
            self.forkserver_error = server.error or "the fork server was not ready in time"
            return False
        return True

    def _forks(self, specs: Sequence[tuple[str, Sequence[str], dict | None, str | None]]) -> list[ForkedProcess | None]:
        """Each (name, argv, env, netns) forked by the fork server; None where it cannot be (the
        caller spawns that one instead)."""
        if self.forkserver is None or not any(forkable(argv) for _, argv, _, _ in specs):
            return [None] * len(specs)
        if not self.wait_forkserver():
            return [None] * len(specs)
        logs = []
        try:
            requests = []
            for name, argv, env, netns in specs:
                path = os.devnull if self.log_dir is None else os.path.join(self.log_dir, f"{name}.log")
                logs.append(os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644))
                requests.append(SpawnRequest(argv, dict(os.environ if env is None else env), logs[-1], logs[-1],
                                             netns, name))
            out: list[ForkedProcess | None] = []
            for result in self.forkserver.spawn_many(requests):
                if isinstance(result, ForkServerError):
                    self.forkserver_error = str(result)
                    out.append(None)
                else:
                    out.append(result)
            return out
        finally:
            for fd in logs:
                os.close(fd)

    # --- spawning -------------------------------------------------------------------------------

    def spawn(
        self, name: str, argv: Sequence[str], *, env: dict | None = None, stdout=None,
        netns: str | None = None, fork: bool = False,
    ) -> Child:
        """Start `argv` as child `name`; `fork`: through the fork server when it can (an agent's
        `agent_command` with its output to its log), else fork + exec."""
        if fork and stdout is None:
            return self.spawn_many([(name, argv, env, netns)], fork=True)[0]
        return self._keep(Child(name, self._popen(name, argv, env, stdout, netns)))

    def spawn_many(self, specs: Sequence[tuple[str, Sequence[str], dict | None, str | None]], *,
                   fork: bool = False) -> list[Child]:
        """`spawn` for each (name, argv, env, netns), output to their logs; with `fork`, the
        fork server gets every request before it answers the first."""
        procs = self._forks(specs) if fork else [None] * len(specs)
        out = []
        for (name, argv, env, netns), proc in zip(specs, procs):
            if proc is not None:
                self.forked += 1
            else:
                proc = self._popen(name, argv, env, None, netns)
            out.append(self._keep(Child(name, proc)))
        return out

    def _keep(self, child: Child) -> Child:
        name = child.name
        with self._lock:
            old = self._children.get(name)
            if old is not None and old.alive():
                old.kill()
            self._children[name] = child
        return child

    def _popen(self, name: str, argv: Sequence[str], env: dict | None, stdout, netns: str | None) -> subprocess.Popen:
        if netns is not None:
            argv = ["ip", "netns", "exec", netns, *argv]
        err = subprocess.DEVNULL
        if self.log_dir is not None:
            err = open(os.path.join(self.log_dir, f"{name}.log"), "ab")
        try:
            return subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=stdout or err, stderr=err,
                env=env, preexec_fn=_child_setup, close_fds=True,
            )
        finally:
            if err is not subprocess.DEVNULL:
                err.close()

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
        # Last: it reaps the forked children, and they die with it.
        if self.forkserver is not None:
            self.forkserver.close(self.grace_s)
            self.forkserver = None
            self.forkserver_error = self.forkserver_error or "stopped"

    def __enter__(self) -> "Children":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
