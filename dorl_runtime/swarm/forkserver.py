"""A pre-loaded fork server for agent processes: pay an agent's imports once per swarm, not per drone.
It forks the world service (`dorl world`) too, which needs the same imports.

An agent process spends 0.5–2 s of CPU importing numpy, zenoh, structlog/rich, pydantic and the
world model before it does anything; 16–64 of them share the machine's few cores at start-up.
The fork server is one process (`python -m dorl_runtime.swarm.forkserver`) that imports all of
that once, with one BLAS thread as `python -m dorl_runtime.agent` sets, and then forks one child
per agent on request. Every agent is still its own OS process with its own process group, its
own environment (only its own role's credentials), its own log file and, where it has one, its
own network namespace.

    server = ForkServer.start(env, log_path)     # Popen: fork + exec, before any Zenoh session
    server.wait_ready(timeout)                   # its imports are done; no thread runs in it
    proc = server.spawn(argv, env, out_fd, err_fd, netns="dr1a3", name="agent-3")
    proc.pid, proc.poll(), proc.wait(timeout)    # the part of subprocess.Popen that children.py uses
    server.close()                               # after the agents are gone

Forking is safe only while nothing but the main thread runs and no Zenoh session (whose Rust
runtime owns threads) exists: the server never opens a session and checks its thread count
(/proc/self/task: Rust threads too) before it reports ready and before every fork. It is started
from the orchestrator's main thread with PR_SET_PDEATHSIG = SIGKILL (children.py), and each agent
it forks carries the same towards the server, so a SIGKILLed orchestrator still leaves no agent.

The protocol is JSON over a SOCK_SEQPACKET socketpair (one message per packet; the log file's
descriptors travel with a spawn request as SCM_RIGHTS); nothing is unpickled:

    server → client  {"ready": pid} | {"error": text}          once, after the imports
    client → server  {"spawn": id, "argv": [...], "env": {...}, "cwd": ..., "netns": ..., "name": ...}
    server → client  {"spawned": id, "pid": pid} | {"failed": id, "error": text}
    server → client  {"exit": pid, "status": returncode}       the server reaps its children

A forked agent's /proc/PID/cmdline is its `python -m dorl_runtime.agent ...` command line, NUL
between the arguments as after exec, so `ps`, the tests and the benchmarks find it as they find
a spawned one: the server starts with a long padding argument, and each child writes its argv
over that memory (the kernel reads the command line from it; without CAP_SYS_RESOURCE, which
moving its end takes, NULs follow up to TITLE_ROOM bytes); its short name (PR_SET_NAME, `ps -o
comm`) is its child name, e.g. `agent-3`. Its /proc/PID/environ still shows the server's
environment (no credentials in it); its real one is os.environ.
"""

from __future__ import annotations

import argparse
import array
import atexit
import ctypes
import gc
import importlib
import json
import os
import random
import resource
import runpy
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

AGENT_MODULE = "dorl_runtime.agent"
# Besides agents, the world service (`dorl world`): it needs what an agent has loaded (numpy,
# Zenoh, pydantic, the world model) and imports its own service module in the child.
FORKABLE_COMMANDS = ("world",)
_MAX_PACKET = 1 << 20  # a spawn request is the argv and one environment: a few KB
_PR_SET_PDEATHSIG = 1
_PR_SET_NAME = 15
_CLONE_NEWNET = 0x40000000
_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# What an agent loads before it joins the swarm (agent/__main__.py, command_line.py and the
# drone's, EPOS agent's and learning drone's paths); what it loads later comes from the same.
PRELOAD = (
    "asyncio", "dorl_runtime.agent.command_line", "dorl_runtime.agent.process", "dorl_runtime.agent.drone",
    "dorl_runtime.agent.flight", "dorl_runtime.agent.learning", "dorl_runtime.agent.runtime",
    "dorl_runtime.config", "dorl_runtime.policy.numpy_policy", "dorl_runtime.logs",
)
TITLE_ROOM = 8192  # bytes of the server's argv a child's command line can take (longer is cut)
_PR_SET_MM = 35
_PR_SET_MM_ARG_END = 9


class ForkServerError(RuntimeError):
    """The fork server could not start, or cannot serve a request."""


@dataclass
class SpawnRequest:
    argv: Sequence[str]  # `python -m dorl_runtime.agent ...` in full (the forked agent's title)
    env: dict  # the whole environment of the agent
    stdout_fd: int  # sent to the server, which dups them onto the child's 1 and 2
    stderr_fd: int
    netns: str | None = None  # a namespace of `ip netns` (/run/netns/NAME)
    name: str = ""  # the child's name: its PR_SET_NAME
    cwd: str | None = None  # default: the caller's


def agent_argv_prefix() -> list[str]:
    """How a spawned agent is started; the rest of its argv is `dorl agent`'s options."""
    return [sys.executable, "-m", AGENT_MODULE]


def forkable(argv: Sequence[str]) -> bool:
    """Whether the fork server can run `argv`: an agent's command line, or `python -m
    dorl_runtime CMD ...` for a CMD of FORKABLE_COMMANDS."""
    argv = list(argv)
    if argv[:3] == agent_argv_prefix():
        return True
    return argv[:3] == [sys.executable, "-m", "dorl_runtime"] and len(argv) > 3 and argv[3] in FORKABLE_COMMANDS


def thread_count() -> int:
    """Threads of this process as the kernel sees them (a Rust runtime's included)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def _send(sock: socket.socket, msg: dict, fds: Sequence[int] = ()) -> None:
    data = json.dumps(msg).encode()
    if fds:
        sock.sendmsg([data], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", fds))])
    else:
        sock.send(data)


# --- the client: the orchestrator's side ------------------------------------------------------


class ForkedProcess:
    """A child of the fork server, as much of subprocess.Popen as the swarm uses: its exit
    status arrives from the server, which reaps it."""

    stdout = None  # a forked agent writes to its log file, never to a pipe of ours
    stdin = None
    stderr = None

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._done = threading.Event()

    def _exited(self, returncode: int) -> None:
        if self.returncode is None:
            self.returncode = returncode
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __repr__(self) -> str:
        return f"ForkedProcess(pid={self.pid}, returncode={self.returncode})"


class ForkServer:
    """The orchestrator's handle on one fork server: spawn requests out, exit statuses in (a
    reader thread records them)."""

    def __init__(self, proc: subprocess.Popen, sock: socket.socket) -> None:
        self.proc = proc
        self._sock = sock
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._closed = threading.Event()  # the connection is gone: nothing more will arrive
        self.error: str | None = None
        self._next_id = 0
        self._pending: dict[int, list] = {}  # request id → [event, reply]
        self._procs: dict[int, ForkedProcess] = {}  # pid → the handle of a child not reaped yet
        self._reader = threading.Thread(target=self._read, name="forkserver-reader", daemon=True)
        self._reader.start()

    @classmethod
    def start(cls, env: dict | None = None, log_path: str | None = None, preexec_fn=None) -> "ForkServer":
        """Start the server process (its imports run while the caller goes on); ForkServerError
        when it cannot even be started. `preexec_fn`: what a child of the caller runs before exec
        (children.py's process group and PR_SET_PDEATHSIG)."""
        if not hasattr(os, "fork") or not hasattr(socket, "SOCK_SEQPACKET"):
            raise ForkServerError("no fork or no SOCK_SEQPACKET on this platform")
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = dict(os.environ if env is None else env)
        for var in _BLAS_VARS:
            env.setdefault(var, "1")  # before numpy loads in the server, as agent/__main__.py does
        log = subprocess.DEVNULL if log_path is None else open(log_path, "ab")
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "dorl_runtime.swarm.forkserver", "--fd", str(theirs.fileno()),
                 "--title-room=" + "_" * TITLE_ROOM],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env, pass_fds=[theirs.fileno()],
                preexec_fn=preexec_fn, close_fds=True,
            )
        except OSError as err:
            ours.close()
            raise ForkServerError(f"cannot start the fork server: {err}") from None
        finally:
            theirs.close()
            if log is not subprocess.DEVNULL:
                log.close()
        return cls(proc, ours)

    @property
    def usable(self) -> bool:
        return self._ready.is_set() and not self._closed.is_set() and self.error is None

    def wait_ready(self, timeout: float) -> bool:
        """Until the server has loaded what an agent needs (True), failed or exited (False), or
        `timeout` passed (False; it may still become ready)."""
        deadline = time.monotonic() + timeout
        while not self._ready.is_set() and not self._closed.is_set() and time.monotonic() < deadline:
            # two events, either of which ends the wait: short slices of one (both bounded)
            self._ready.wait(min(max(0.0, deadline - time.monotonic()), 0.05))
        return self.usable

    def spawn(self, argv: Sequence[str], env: dict, stdout_fd: int, stderr_fd: int, *, netns: str | None = None,
              name: str = "", cwd: str | None = None, timeout: float = 10.0) -> ForkedProcess:
        """Fork an agent: `argv` is its full `python -m dorl_runtime.agent ...` command line."""
        result = self.spawn_many([SpawnRequest(argv, env, stdout_fd, stderr_fd, netns, name, cwd)], timeout)[0]
        if isinstance(result, ForkServerError):
            raise result
        return result

    def spawn_many(self, requests: Sequence["SpawnRequest"], timeout: float = 10.0) -> list[ForkedProcess | ForkServerError]:
        """Fork several agents: every request is sent before the first answer is awaited, so the
        round trips overlap (the server forks while the first children already run)."""
        slots: list[tuple[int, threading.Event] | ForkServerError] = []
        for r in requests:
            if not forkable(r.argv):
                slots.append(ForkServerError(f"the fork server runs agents and `dorl {'/'.join(FORKABLE_COMMANDS)}` "
                                             f"only, not {list(r.argv[:4])}"))
                continue
            if not self.usable:
                slots.append(ForkServerError(self.error or "the fork server is not ready"))
                continue
            event = threading.Event()
            with self._lock:
                rid = self._next_id
                self._next_id += 1
                self._pending[rid] = [event, None]
            request = {"spawn": rid, "argv": list(r.argv), "env": dict(r.env), "cwd": r.cwd or os.getcwd(),
                       "netns": r.netns, "name": r.name}
            try:
                with self._send_lock:
                    _send(self._sock, request, [r.stdout_fd, r.stderr_fd])
            except OSError as err:
                with self._lock:
                    self._pending.pop(rid, None)
                self._fail(f"fork server gone: {err}")
                slots.append(ForkServerError(self.error))
                continue
            slots.append((rid, event))
        deadline = time.monotonic() + timeout
        out: list[ForkedProcess | ForkServerError] = []
        for slot in slots:
            if isinstance(slot, ForkServerError):
                out.append(slot)
                continue
            rid, event = slot
            if not event.wait(max(0.0, deadline - time.monotonic())):
                # a late fork would be a child nobody tracks: end the server, and with it any such child
                self._fail(f"no answer to a spawn request within {timeout} s")
                event.wait(5.0)  # the reader answers every pending request once the server is gone
            with self._lock:
                reply = self._pending.pop(rid, [None, None])[1]
            if reply is not None and "proc" in reply:
                out.append(reply["proc"])
            else:
                out.append(ForkServerError((reply or {}).get("error") or self.error or "the fork server is gone"))
        return out

    def _read(self) -> None:
        try:
            while True:
                data = self._sock.recv(_MAX_PACKET)
                if not data:
                    break
                msg = json.loads(data)
                if "exit" in msg:
                    with self._lock:
                        proc = self._procs.pop(msg["exit"], None)
                    if proc is not None:
                        proc._exited(int(msg["status"]))
                elif "spawned" in msg or "failed" in msg:
                    with self._lock:
                        slot = self._pending.get(msg.get("spawned", msg.get("failed")))
                        if "pid" in msg:
                            # registered before the next message: its exit may be that one
                            msg["proc"] = self._procs[msg["pid"]] = ForkedProcess(msg["pid"], msg.get("argv", []))
                    if slot is not None:
                        slot[1] = msg
                        slot[0].set()
                elif "ready" in msg:
                    self._ready.set()
                elif "error" in msg:
                    self.error = str(msg["error"])
                    break
        except (OSError, ValueError) as err:
            self.error = self.error or f"fork server connection: {err}"
        finally:
            self._closed.set()
            self._orphaned()

    def _orphaned(self) -> None:
        """The server is gone: its children died with it (PR_SET_PDEATHSIG = SIGKILL), or die now."""
        with self._lock:
            procs, self._procs = list(self._procs.values()), {}
            pending, self._pending = list(self._pending.values()), {}
        for event, _ in pending:
            event.set()
        deadline = time.monotonic() + 2.0
        for proc in procs:
            while _running(proc.pid) and time.monotonic() < deadline:
                time.sleep(0.01)  # another process's death: no event of ours to wait on
            proc._exited(-signal.SIGKILL)

    def _fail(self, why: str) -> None:
        self.error = self.error or why
        try:
            self.proc.kill()
        except OSError:
            pass

    def close(self, grace_s: float = 3.0) -> None:
        """End the server (after its children: it outliving them is what reaps them)."""
        try:
            self._sock.shutdown(socket.SHUT_RDWR)  # the server exits at end of input
        except OSError:
            pass
        try:
            self.proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=grace_s + 2.0)
        self._sock.close()


def _running(pid: int) -> bool:
    """Whether `pid` is a process that still runs (not gone, not a zombie)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return False
    return stat[stat.rindex(b")") + 2:][:1] not in (b"Z", b"X")


# --- the server -------------------------------------------------------------------------------


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _preload() -> None:
    for var in _BLAS_VARS:
        os.environ.setdefault(var, "1")
    for module in PRELOAD:
        importlib.import_module(module)


def _enter_netns(name: str) -> None:
    for folder in ("/run/netns", "/var/run/netns"):
        path = os.path.join(folder, name)
        if os.path.exists(path):
            break
    else:
        raise OSError(f"no network namespace {name!r}")
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        libc = _libc()
        if libc.setns(fd, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns {name}: {os.strerror(err)}")
    finally:
        os.close(fd)


def _in_child(req: dict, fds: list[int], server_pid: int, server_fds: list[int]) -> None:
    """Runs in the forked child; never returns."""
    rc = 127
    try:
        os.setpgid(0, 0)
        libc = _libc()
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != server_pid:  # the server died before the line above took effect
            os._exit(rc)
        # the server's signal set-up is not the agent's: Python's defaults, as after exec
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for fd in server_fds:
            os.close(fd)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.dup2(fds[0], 1)  # from here on, whatever goes wrong is on the agent's own log
        os.dup2(fds[1], 2)
        os.closerange(3, _max_fd())  # close_fds=True: the server's descriptors are not the agent's
        if req.get("netns"):
            _enter_netns(req["netns"])  # fails: exit 127, never run outside the namespace
        os.chdir(req.get("cwd") or "/")
        env = {str(k): str(v) for k, v in req["env"].items()}
        for var in _BLAS_VARS:
            env.setdefault(var, "1")  # what agent/__main__.py leaves in a spawned agent's environment
        os.environ.clear()
        os.environ.update(env)
        tempfile.tempdir = None  # the server's cached TMPDIR is not the agent's
        argv = list(req["argv"])
        agent = argv[:3] == agent_argv_prefix()
        args = argv[3:]
        package = os.path.dirname(os.path.dirname(sys.modules["dorl_runtime.agent.command_line"].__file__))
        sys.argv = [os.path.join(package, "agent" if agent else "", "__main__.py"), *args]
        _set_title(argv, req.get("name") or "agent")
        _reseed()
        if agent:
            # loaded by _preload already; here, in the child, only to be named (swarm/ may not need agent/ at import)
            from dorl_runtime.agent.command_line import main

            rc = main(args)
        elif args[:1] and args[0] in FORKABLE_COMMANDS:
            # `python -m dorl_runtime world ...` as exec would run it, from sys.argv: the CLI and the
            # service module are the child's own imports, on top of the server's (they would delay
            # every agent's fork if the server loaded them); it leaves through SystemExit
            runpy.run_module("dorl_runtime", run_name="__main__", alter_sys=True)
            rc = 0
        else:
            raise ValueError(f"not a command the fork server runs: {argv[:4]}")
        rc = 0 if rc is None else int(rc)
    except SystemExit as exc:
        code = exc.code
        if code is None:
            rc = 0
        elif isinstance(code, int):
            rc = code
        else:
            print(code, file=sys.stderr)
            rc = 1
    except BaseException:  # as the interpreter would: the traceback on stderr, exit 1
        try:
            sys.excepthook(*sys.exc_info())
        except BaseException:
            pass
        rc = 1
    finally:
        try:
            atexit._run_exitfuncs()
            sys.stdout.flush()
            sys.stderr.flush()
        except BaseException:
            pass
        os._exit(rc & 0xFF if rc >= 0 else 1)


def _max_fd() -> int:
    try:
        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        return soft if 0 < soft < (1 << 20) else 65536
    except (OSError, ValueError):
        return 65536


_AREA: tuple[int, int] | None = None  # the server's whole argv area, before it shortened its own


def _argv_area() -> tuple[int, int] | None:
    """Where the kernel reads this process's command line: arg_start, arg_end (proc(5) fields 48-49)."""
    if _AREA is not None:
        return _AREA
    try:
        with open("/proc/self/stat", "rb") as f:
            stat = f.read()
        fields = stat[stat.rindex(b")") + 2:].split()
        start, end = int(fields[45]), int(fields[46])
    except (OSError, IndexError, ValueError):
        return None
    return (start, end) if 0 < start < end else None


def _write_cmdline(argv: Sequence[str]) -> bool:
    """Make /proc/self/cmdline read `argv`: written, NUL-separated, over the original arguments
    (Python keeps its own copies); the rest of the area stays NUL, which the kernel then reports
    as it is (where arg_end may be moved, CAP_SYS_RESOURCE, the tail goes too)."""
    area = _argv_area()
    if area is None:
        return False
    start, end = area
    room = end - start
    data = b"\0".join(os.fsencode(a) for a in argv) + b"\0"
    if len(data) > room:
        data = data[:room - 1] + b"\0"
    ctypes.memmove(start, data.ljust(room, b"\0"), room)
    # without CAP_SYS_RESOURCE this is refused and the command line ends in NULs up to the room
    ul = ctypes.c_ulong
    _libc().prctl(ctypes.c_int(_PR_SET_MM), ul(_PR_SET_MM_ARG_END), ul(start + len(data)), ul(0), ul(0))
    return True


def _set_title(argv: list[str], name: str) -> None:
    _write_cmdline(argv)
    _libc().prctl(_PR_SET_NAME, ctypes.c_char_p(name.encode()[:15]), 0, 0, 0)


def _reseed() -> None:
    """Fresh draws for what was seeded in the server: each agent would have had its own."""
    random.seed()  # os.register_at_fork does it too; cheap to be sure
    np_random = sys.modules.get("numpy.random")
    if np_random is not None:
        np_random.seed()


def _note(what: str) -> None:
    """A line on the server's log, stamped as the structlog lines of the other logs are."""
    now = time.time()
    stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now * 1e6) % 1000000:06d}Z"
    print(f"{stamp} {what}", file=sys.stderr, flush=True)


def _reap(sock: socket.socket, children: set[int]) -> None:
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            children.clear()
            return
        if pid == 0:
            return
        children.discard(pid)
        _send(sock, {"exit": pid, "status": os.waitstatus_to_exitcode(status)})


def serve(sock: socket.socket) -> int:
    """The server's loop: fork on each request, report each exit; ends at end of input."""
    server_pid = os.getpid()
    try:
        _preload()
    except BaseException as err:  # whatever it is, the client falls back to spawning
        _send(sock, {"error": f"preload failed: {type(err).__name__}: {err}"})
        return 1
    gc.freeze()  # what was loaded stays on pages the children share (a collection would touch them)
    if thread_count() != 1 or threading.active_count() != 1:
        _send(sock, {"error": f"{thread_count()} threads run after the imports: unsafe to fork"})
        return 1
    wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # the wake-up fd is what the loop waits on
    signal.set_wakeup_fd(wake_w)
    children: set[int] = set()
    _send(sock, {"ready": server_pid})
    _note(f"ready: pid {server_pid}, {len(sys.modules)} modules loaded")
    poller = select.poll()
    poller.register(sock.fileno(), select.POLLIN)
    poller.register(wake_r, select.POLLIN)
    while True:
        for fd, _events in poller.poll():
            if fd == wake_r:
                try:
                    while os.read(wake_r, 512):
                        pass
                except BlockingIOError:
                    pass
                continue
            msg, ancdata, _flags, _addr = sock.recvmsg(_MAX_PACKET, socket.CMSG_SPACE(2 * 4))
            fds: list[int] = []
            for level, kind, data in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                    fds.extend(array.array("i", data[:len(data) - len(data) % 4]))
            if not msg:
                for fd_ in fds:
                    os.close(fd_)
                return 0  # the orchestrator closed its end: the children die with us
            _serve_one(sock, json.loads(msg), fds, children, server_pid, [sock.fileno(), wake_r, wake_w])
        _reap(sock, children)


def _serve_one(sock: socket.socket, req: dict, fds: list[int], children: set[int], server_pid: int,
               server_fds: list[int]) -> None:
    rid = req.get("spawn")
    try:
        if len(fds) != 2:
            raise ForkServerError(f"a spawn request carries 2 descriptors, not {len(fds)}")
        if thread_count() != 1:
            raise ForkServerError(f"{thread_count()} threads run in the fork server: unsafe to fork")
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _in_child(req, fds, server_pid, server_fds)
        try:
            os.setpgid(pid, pid)  # as the child does: whoever runs first, the group exists at once
        except OSError:
            pass  # the child has exec'd nothing, so EACCES cannot happen; it may have exited already
        children.add(pid)
        _send(sock, {"spawned": rid, "pid": pid, "argv": req.get("argv", [])})
        _note(f"forked {req.get('name') or 'agent'} pid {pid}")
    except Exception as err:  # the request fails, the server serves on
        _send(sock, {"failed": rid, "error": f"{type(err).__name__}: {err}"})
    finally:
        for fd in fds:
            os.close(fd)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dorl_runtime.swarm.forkserver")
    parser.add_argument("--fd", type=int, required=True, help="this end of the orchestrator's socketpair")
    parser.add_argument("--title-room", default="", help="padding: the room a child's command line takes")
    args = parser.parse_args(argv)
    global _AREA
    _AREA = _argv_area()  # with the padding: the room every child's command line takes
    # `ps` shows the server as it is, not its padding
    _write_cmdline([sys.executable, "-m", "dorl_runtime.swarm.forkserver", "--fd", str(args.fd)])
    _libc().prctl(_PR_SET_NAME, ctypes.c_char_p(b"dorl-forkserver"), 0, 0, 0)
    sock = socket.socket(fileno=args.fd)
    try:
        return serve(sock)
    except (BrokenPipeError, ConnectionResetError):
        return 0  # the orchestrator went away mid-message


if __name__ == "__main__":
    sys.exit(main())
