"""The processes of a swarm on this machine: the router, the agents, and what they run on.

On loopback the router listens on a free TCP port; when a fault plan cuts, slows or drops links
(or `--netns` asks for it) every agent gets its own network namespace and veth link, and — on a
kernel without netem — agents a plan will delay connect through a delaying relay instead of the
router itself. The router also listens on a Unix socket for the orchestrator's own session, off
the measured links.

Everything a swarm leaves on this machine lives in one scratch folder, `<tmp>/dorl-<swarm>-*`: the
router's socket, the children's logs (without `--log-dir`), their own temporary files (TMPDIR
points there, so the router's password file too), `owner.json` (the orchestrator's pid, its start
time and the boot it ran in) and `namespaces` (each namespace's name, written before it is made).
A SIGKILLed orchestrator cannot remove them; the next swarm to start does (`reap_dead_runs`),
for every folder whose owner is no longer that same process — never one a live orchestrator owns.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

from dorl_runtime.agent import roles
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.swarm.children import Child, Children, agent_command, dorl_command
from dorl_runtime.swarm.netns import Topology, delete_namespaces, netem_available
from dorl_runtime.swarm.relay import DelayRelay
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec
from dorl_runtime.swarm.wirebytes import LinkMeter, TcpMeter

OWNER_FILE = "owner.json"  # who made a scratch folder: {"pid", "start", "boot"}
NETNS_LEDGER = "namespaces"  # the namespaces its topology made, one name a line
NETNS_ROUTER_PORT = 7447  # the router has its namespace to itself: the standard port is free
RELAY_PORT = 7448  # delay relays listen here, on each agent's router-side veth address


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _start_ticks(pid: int) -> int | None:
    """When the process started (clock ticks since boot, /proc/PID/stat field 22); None if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    # the command name (field 2) may hold spaces and parentheses: count from its closing one
    return int(stat[stat.rindex(b")") + 2:].split()[19])


def _boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id", encoding="ascii") as f:
            return f.read().strip()
    except OSError:
        return ""


def owner_record(pid: int | None = None) -> dict:
    """What identifies a process across pid reuse: its pid, start time and boot."""
    pid = os.getpid() if pid is None else pid
    return {"pid": pid, "start": _start_ticks(pid), "boot": _boot_id()}


def owner_alive(owner: dict) -> bool:
    """Whether the very process `owner_record` described still runs (not a later one with its pid)."""
    try:
        pid = int(owner["pid"])
        if owner.get("boot", "") != _boot_id():
            return False
        if owner.get("start") is None:  # recorded without /proc: the pid is all there is
            os.kill(pid, 0)
            return True
        return _start_ticks(pid) == owner["start"]
    except PermissionError:
        return True  # someone else's process has that pid: not ours to judge
    except (ProcessLookupError, KeyError, TypeError, ValueError):
        return False


def reap_dead_runs(tmp_dir: str | None = None) -> list[str]:
    """Remove the scratch folders (and the namespaces they list) of orchestrators that died
    without cleaning up; returns the folders removed. Folders without an owner file, of another
    user, or of a live owner are left alone."""
    root = tmp_dir or tempfile.gettempdir()
    try:
        entries = [e for e in os.scandir(root) if e.name.startswith("dorl-")]
    except OSError:
        return []
    removed = []
    uid = os.getuid()
    for entry in entries:
        try:
            if not entry.is_dir(follow_symlinks=False) or entry.stat(follow_symlinks=False).st_uid != uid:
                continue
            with open(os.path.join(entry.path, OWNER_FILE), encoding="utf-8") as f:
                owner = json.load(f)
        except (OSError, ValueError):
            continue
        if not isinstance(owner, dict) or owner_alive(owner):
            continue
        delete_namespaces(os.path.join(entry.path, NETNS_LEDGER))
        shutil.rmtree(entry.path, ignore_errors=True)
        removed.append(entry.path)
    return removed


def _make_scratch(swarm: str) -> str:
    """A fresh `dorl-<swarm>-*` folder that names its owner (this process) from the start."""
    path = tempfile.mkdtemp(prefix=f"dorl-{swarm}-")
    part = os.path.join(path, OWNER_FILE + ".part")
    with open(part, "w", encoding="utf-8") as f:
        json.dump(owner_record(), f)
    os.replace(part, os.path.join(path, OWNER_FILE))  # a reaper sees a whole record or none
    return path


class SwarmProcesses:
    """Starts and stops the router and agent processes of one swarm (and their namespaces)."""

    def __init__(self, spec: SwarmSpec, credentials: Credentials) -> None:
        self.spec = spec
        self.credentials = credentials
        self.reaped = reap_dead_runs()  # what SIGKILLed orchestrators before this one left
        self._tmp = _make_scratch(spec.swarm)
        self.children = Children(log_dir=spec.log_dir or self._tmp)
        self.topology: Topology | None = None
        self.port = 0
        self.socket_path = os.path.join(self._tmp, "router.sock")
        self.relays: dict[int, DelayRelay] = {}  # agent → its relay, where delay faults need one

    @property
    def router_socket(self) -> str:
        """The endpoint of the orchestrator's own session."""
        return f"unixsock-stream/{self.socket_path}"

    # --- start ----------------------------------------------------------------------------------

    async def start_router(self, on_up: Callable[[], None] | None = None) -> None:
        """The router (and the fork server); `on_up` runs as soon as the router serves, before the
        wait for the fork server: a flying swarm's world starts there, beside the server's imports."""
        spec = self.spec
        # First, before any Zenoh session of ours: its imports run while the router starts.
        self.children.start_forkserver(self._auth_env(None), spec.ready_timeout_s)
        if spec.needs_netns:
            self.topology = Topology(list(spec.agents), ledger=os.path.join(self._tmp, NETNS_LEDGER))
            self.topology.__enter__()
            self.port = NETNS_ROUTER_PORT
            listen = [f"tcp/0.0.0.0:{self.port}"]
        else:
            self.port = free_port()
            listen = [f"tcp/127.0.0.1:{self.port}"]
        listen.append(self.router_socket)
        if self.topology is not None:
            await self._start_relays()
        # Every process its own user (agent/roles.py): the router enforces what each may say.
        dictionary = roles.write_dictionary(Path(self._tmp) / "users.txt", self.credentials, spec.swarm,
                                            roles.swarm_users(spec.agents))
        argv = dorl_command("router", "--lease-ms", str(spec.lease_ms), *sum((["--listen", l] for l in listen), []),
                            "--auth-file", str(dictionary), "--roles", spec.swarm)
        router = self.children.spawn(
            "router", argv, env=self._auth_env(None), stdout=subprocess.PIPE,
            netns=self.topology.router_ns if self.topology else None,
        )
        try:
            await self._wait_router(router)
        finally:
            dictionary.unlink(missing_ok=True)  # read at the router's start: no passwords left on disk
        if on_up is not None:
            on_up()
        # the agents come next: fork them from a loaded server, or spawn them if it fails
        await asyncio.to_thread(self.children.wait_forkserver)

    async def _start_relays(self) -> None:
        faults = self.spec.faults.faults if self.spec.faults else ()
        delayed = [f for f in faults if f.action == "delay"]
        if not delayed or netem_available():
            return
        victims: set[int] = set()
        for f in delayed:
            victims |= set(self.spec.agents) if "root" in f.agents else {int(a) for a in f.agents}
        for a in sorted(victims):
            link = self.topology.links[a]
            relay = DelayRelay(self.topology.router_ns, (link.router_addr, RELAY_PORT), ("127.0.0.1", self.port))
            await relay.start()
            self.relays[a] = relay

    async def _wait_router(self, router: Child) -> None:
        loop = asyncio.get_running_loop()
        line = await asyncio.wait_for(loop.run_in_executor(None, router.proc.stdout.readline),
                                      self.spec.ready_timeout_s)
        if not line.startswith(b"dorl-router ready"):
            raise SwarmError(f"router did not start (exit {router.proc.poll()}); see {self.children.log_dir}/router.log")

    def spawn_agents(self) -> None:
        # one batch: the fork server has every request before it answers the first
        self.children.spawn_many([self._agent_spawn(a) for a in self.spec.agents], fork=True)

    def spawn_agent(self, agent: int) -> Child:
        # Spawned from the loop's (main) thread: PR_SET_PDEATHSIG follows the spawning thread.
        return self.children.spawn_many([self._agent_spawn(agent)], fork=True)[0]

    def _agent_spawn(self, agent: int) -> tuple[str, list[str], dict, str | None]:
        """(name, argv, env, netns) of an agent: its role's credentials only, its namespace."""
        return (f"agent-{agent}", self.agent_argv(agent), self._auth_env(roles.agent_user(agent)),
                self.topology.agent_ns(agent) if self.topology else None)

    def agent_argv(self, agent: int) -> list[str]:
        spec = self.spec
        if agent in self.relays:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{RELAY_PORT}"
        elif self.topology is not None:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{self.port}"
        else:
            endpoint = f"tcp/127.0.0.1:{self.port}"
        # The lean entry point: same options as `dorl agent`, without the rest of the CLI.
        argv = agent_command(
            "--id", str(agent), "--swarm", spec.swarm, "--connect", endpoint,
            "--lease-ms", str(spec.lease_ms), "--epos-timeout", str(spec.epos_timeout_s),
        )
        if spec.dataset is not None:
            argv += ["--dataset", str(spec.dataset)]
        if spec.max_plans is not None:
            argv += ["--plans", str(spec.max_plans)]
        if spec.target is not None:
            argv += ["--target", str(spec.target)]
        return argv + list(spec.agent_args)

    def spawn_world(self, args: list[str]) -> Child:
        """The world service of a flying swarm, beside the router (its namespace, when there is one):
        the physics stand-in is no drone, and its links are not the drones' links."""
        argv = dorl_command("world", "--swarm", self.spec.swarm, "--connect", f"tcp/127.0.0.1:{self.port}",
                            "--lease-ms", str(self.spec.lease_ms), *args)
        return self.children.spawn("world", argv, env=self._auth_env(roles.WORLD),
                                   netns=self.topology.router_ns if self.topology else None, fork=True)

    @property
    def forks(self) -> bool:
        """Whether a fork server was started (it may still fail: then children are spawned)."""
        return self.children.forkserver is not None

    def world(self) -> Child | None:
        return self.children.get("world")

    def credentials_for(self, user: str) -> Credentials:
        """Role `user`'s credentials in this swarm (agent/roles.py)."""
        return roles.role_credentials(self.credentials, self.spec.swarm, user)

    def _auth_env(self, user: str | None) -> dict:
        """A child's environment: role `user`'s credentials only (none for the router itself)."""
        env = dict(os.environ)
        env.pop("DORL_ZENOH_USER", None)
        env.pop("DORL_ZENOH_PASSWORD", None)
        if user is not None:
            creds = self.credentials_for(user)
            env["DORL_ZENOH_USER"] = creds.user
            env["DORL_ZENOH_PASSWORD"] = creds.password
        env["TMPDIR"] = self._tmp  # what the children write there goes with the scratch folder
        return env

    # --- while running --------------------------------------------------------------------------

    def agent(self, agent: int) -> Child | None:
        return self.children.get(f"agent-{agent}")

    def alive_agents(self) -> list[int]:
        """The agents whose process runs and is not frozen."""
        out = []
        for a in self.spec.agents:
            c = self.agent(a)
            if c is not None and c.alive() and not c.frozen:
                out.append(a)
        return out

    def exited(self) -> list[str]:
        return [c.name for c in self.children.all() if not c.alive()]

    def wire_meter(self) -> LinkMeter | TcpMeter:
        """What measures the bytes that cross the network during one run, by link as well."""
        if self.topology is not None:
            return LinkMeter(self.topology.link_bytes, self.link_label)
        return TcpMeter(self.port, classify=self.process_link)

    def link_label(self, link: int) -> str:
        """Whose veth link a link id is: the agents' (a training swarm's learner has one too)."""
        return "drones" if self.spec.dataset is None else "agents"

    def process_link(self, pid: int) -> str | None:
        """Whose link a client process's socket is: the drones', the world's, the learner's."""
        for child in self.children.all():
            if child.pid == pid:
                name = child.name
                return name if name in ("world", "learner") else ("drones" if self.spec.dataset is None else "agents")
        return None

    # --- stop -----------------------------------------------------------------------------------

    def stop_children(self) -> None:
        self.children.stop_all()

    async def close(self) -> None:
        """After `stop_children`: the relays, the namespaces and the scratch folder."""
        for relay in self.relays.values():
            await relay.close()
        self.relays.clear()
        if self.topology is not None:
            self.topology.close()
            self.topology = None
        shutil.rmtree(self._tmp, ignore_errors=True)
