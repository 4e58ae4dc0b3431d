"""The processes of a swarm on this machine: the router, the agents, and what they run on.

On loopback the router listens on a free TCP port; when a fault plan cuts, slows or drops links
(or `--netns` asks for it) every agent gets its own network namespace and veth link, and — on a
kernel without netem — agents a plan will delay connect through a delaying relay instead of the
router itself. The router also listens on a Unix socket for the orchestrator's own session, off
the measured links.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
import tempfile

from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.swarm.children import Child, Children, dorl_command
from dorl_runtime.swarm.netns import Topology, netem_available
from dorl_runtime.swarm.relay import DelayRelay
from dorl_runtime.swarm.spec import SwarmError, SwarmSpec
from dorl_runtime.swarm.wirebytes import LinkMeter, TcpMeter

NETNS_ROUTER_PORT = 7447  # the router has its namespace to itself: the standard port is free
RELAY_PORT = 7448  # delay relays listen here, on each agent's router-side veth address


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class SwarmProcesses:
    """Starts and stops the router and agent processes of one swarm (and their namespaces)."""

    def __init__(self, spec: SwarmSpec, credentials: Credentials) -> None:
        self.spec = spec
        self.credentials = credentials
        self._tmp = tempfile.mkdtemp(prefix=f"dorl-{spec.swarm}-")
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

    async def start_router(self) -> None:
        spec = self.spec
        if spec.needs_netns:
            self.topology = Topology(list(spec.agents))
            self.topology.__enter__()
            self.port = NETNS_ROUTER_PORT
            listen = [f"tcp/0.0.0.0:{self.port}"]
        else:
            self.port = free_port()
            listen = [f"tcp/127.0.0.1:{self.port}"]
        listen.append(self.router_socket)
        if self.topology is not None:
            await self._start_relays()
        argv = dorl_command("router", "--lease-ms", str(spec.lease_ms), *sum((["--listen", l] for l in listen), []))
        router = self.children.spawn(
            "router", argv, env=self._auth_env(), stdout=subprocess.PIPE,
            netns=self.topology.router_ns if self.topology else None,
        )
        await self._wait_router(router)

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
        for a in self.spec.agents:
            self.spawn_agent(a)

    def spawn_agent(self, agent: int) -> Child:
        # Spawned from the loop's (main) thread: PR_SET_PDEATHSIG follows the spawning thread.
        return self.children.spawn(
            f"agent-{agent}", self.agent_argv(agent), env=self._auth_env(),
            netns=self.topology.agent_ns(agent) if self.topology else None,
        )

    def agent_argv(self, agent: int) -> list[str]:
        spec = self.spec
        if agent in self.relays:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{RELAY_PORT}"
        elif self.topology is not None:
            endpoint = f"tcp/{self.topology.links[agent].router_addr}:{self.port}"
        else:
            endpoint = f"tcp/127.0.0.1:{self.port}"
        # The lean entry point: same options as `dorl agent`, without the rest of the CLI.
        argv = [
            sys.executable, "-m", "dorl_runtime.agent", "--id", str(agent), "--swarm", spec.swarm, "--connect", endpoint,
            "--dataset", str(spec.dataset), "--lease-ms", str(spec.lease_ms),
            "--epos-timeout", str(spec.epos_timeout_s),
        ]
        if spec.max_plans is not None:
            argv += ["--plans", str(spec.max_plans)]
        if spec.target is not None:
            argv += ["--target", str(spec.target)]
        return argv

    def _auth_env(self) -> dict:
        env = dict(os.environ)
        env["DORL_ZENOH_USER"] = self.credentials.user
        env["DORL_ZENOH_PASSWORD"] = self.credentials.password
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
        """What measures the bytes that cross the network during one run."""
        if self.topology is not None:
            return LinkMeter(self.topology.link_bytes)
        return TcpMeter(self.port)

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
