"""A flying swarm across two sites: two Zenoh routers on separate network namespaces joined to
each other over one slow link, drones split between them, the world at site A.

    report = await fly_two_sites(SitesSpec(sites=([0, 1], [2, 3]), seeds=[0], delay_ms=20,
                                           agent_args=["--method", "epos", "--set", "drones=4", ...],
                                           world_args=["--set", "drones=4", ...]))

    site A: namespace dr<a>r  router A (tcp 7447; a Unix socket for the trigger), the world
            dr<a>a<i>         one per drone of site A, a veth to router A
    site B: namespace dr<b>r  router B, which connects to router A across the site link
            dr<b>a<i>         one per drone of site B, a veth to router B
    site link: a veth between dr<a>r and dr<b>r (10.214.0.0/30), delayed `delay_ms` each way

The delay is `tc netem` on both ends of the site link; on a kernel without netem, router B
connects to a delaying relay (`swarm/relay.py`) listening on site A's end of the link instead,
which holds every chunk `delay_ms` in each direction — the bytes still cross the link's veth.

The episodes are flown by the remote flyer (`swarm/fly_remote.py`) through router A's Unix
socket, so the trigger's own session stays off every measured link. Its report gains what the
kernel counted from formation to the last episode: `communication.wire_bytes` (every drone's
veth to its site's router) and `sites.link` (the site link, each direction, frames with their
headers). What crosses the site link: EPOS and observation-round messages between drones of
different sites, site B's flights to the world and its readings back, episode starts, and the
reports of site B's drones to the trigger, plus Zenoh's own keep-alives and declarations.

Everything lives in one scratch folder `<tmp>/dorl-<swarm>-*` with an owner record and the
namespace ledger, so a SIGKILLed run's namespaces are removed by the next swarm that starts
(`processes.reap_dead_runs`); on every normal or failing exit the processes, the relay, the
namespaces and the folder go at once.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from typing import Any

from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.swarm.children import Child, Children, dorl_command
from dorl_runtime.swarm.fly_remote import RemoteFlySpec, fly_remote
from dorl_runtime.swarm.netns import SiteLink, Topology, join_namespaces, netem_available
from dorl_runtime.swarm.processes import NETNS_LEDGER, NETNS_ROUTER_PORT, OWNER_FILE, RELAY_PORT, owner_record, reap_dead_runs
from dorl_runtime.swarm.relay import DelayRelay
from dorl_runtime.swarm.spec import SwarmError
from dorl_runtime.swarm.wirebytes import LinkMeter


@dataclass
class SitesSpec:
    sites: tuple[list[int], list[int]]  # the drones of site A (with the world), of site B
    seeds: list[int]
    agent_args: list[str]  # every drone's --method, --config/--set, --policy
    world_args: list[str]  # the world's --config/--set/--testbed (the drones' scenario)
    method: str = "epos"  # what the report calls it (the drones' --method decides)
    delay_ms: float = 20.0  # on the site link, each direction
    lease_ms: int = 1000
    ready_timeout_s: float = 60.0
    episode_timeout_s: float = 300.0
    log_dir: str | None = None  # keep the children's logs here (else the scratch folder, removed)
    swarm: str = field(default_factory=lambda: f"s{secrets.token_hex(4)}")

    def __post_init__(self) -> None:
        a, b = self.sites
        if not a or not b:
            raise ValueError(f"sites={self.sites}: each site needs at least one drone")
        drones = sorted(a + b)
        if drones != list(range(len(drones))):
            raise ValueError(f"sites={self.sites}: the drones of both sites must be 0..U-1, each once")
        if not self.delay_ms >= 0:
            raise ValueError(f"delay_ms={self.delay_ms}: must be >= 0")

    @property
    def drones(self) -> int:
        return len(self.sites[0]) + len(self.sites[1])


def _scratch(swarm: str) -> str:
    """A `dorl-<swarm>-*` folder that names its owner from the start (a reaper sees all or none)."""
    path = tempfile.mkdtemp(prefix=f"dorl-{swarm}-")
    part = os.path.join(path, OWNER_FILE + ".part")
    with open(part, "w", encoding="utf-8") as f:
        json.dump(owner_record(), f)
    os.replace(part, os.path.join(path, OWNER_FILE))
    return path


class TwoSites:
    """The namespaces, links and processes of a two-site swarm; `close` removes them all."""

    def __init__(self, spec: SitesSpec) -> None:
        self.spec = spec
        reap_dead_runs()  # namespaces that SIGKILLed runs before this one left behind
        self.tmp = _scratch(spec.swarm)
        ledger = os.path.join(self.tmp, NETNS_LEDGER)
        tag_a = secrets.token_hex(2)
        tag_b = next(t for t in iter(lambda: secrets.token_hex(2), None) if t != tag_a)
        self.site_a = Topology(list(spec.sites[0]), tag=tag_a, ledger=ledger)
        self.site_b = Topology(list(spec.sites[1]), tag=tag_b, ledger=ledger)
        self.link: SiteLink | None = None
        self.relay: DelayRelay | None = None
        self.shaped_by = "none"
        self.children = Children(log_dir=spec.log_dir or self.tmp)
        self.credentials = Credentials("dorl", secrets.token_urlsafe(18))
        self.socket_path = os.path.join(self.tmp, "router-a.sock")

    @property
    def trigger_endpoint(self) -> str:
        return f"unixsock-stream/{self.socket_path}"

    async def start(self) -> None:
        spec = self.spec
        self.site_a.__enter__()
        self.site_b.__enter__()
        self.link = join_namespaces(self.site_a.router_ns, self.site_b.router_ns)
        upstream = f"tcp/{self.link.addr_a}:{NETNS_ROUTER_PORT}"
        if spec.delay_ms > 0 and netem_available():
            self.link.delay(spec.delay_ms)
            self.shaped_by = "netem"
        elif spec.delay_ms > 0:
            self.relay = DelayRelay(self.site_a.router_ns, (self.link.addr_a, RELAY_PORT),
                                    ("127.0.0.1", NETNS_ROUTER_PORT))
            self.relay.set_delay(spec.delay_ms)
            await self.relay.start()
            upstream = f"tcp/{self.link.addr_a}:{RELAY_PORT}"
            self.shaped_by = "relay"
        port = str(NETNS_ROUTER_PORT)
        await self._router("router-a", self.site_a, ["--listen", f"tcp/0.0.0.0:{port}",
                                                     "--listen", self.trigger_endpoint])
        await self._router("router-b", self.site_b, ["--listen", f"tcp/0.0.0.0:{port}", "--connect", upstream])
        self.children.spawn("world", dorl_command(
            "world", "--swarm", spec.swarm, "--connect", f"tcp/127.0.0.1:{port}", "--lease-ms", str(spec.lease_ms),
            *spec.world_args), env=self._env(), netns=self.site_a.router_ns)
        for site in (self.site_a, self.site_b):
            for drone, link in site.links.items():
                argv = [sys.executable, "-m", "dorl_runtime.agent", "--id", str(drone), "--swarm", spec.swarm,
                        "--connect", f"tcp/{link.router_addr}:{port}", "--lease-ms", str(spec.lease_ms),
                        *spec.agent_args]
                self.children.spawn(f"drone-{drone}", argv, env=self._env(), netns=link.netns)

    async def _router(self, name: str, site: Topology, listen_connect: list[str]) -> Child:
        argv = dorl_command("router", "--lease-ms", str(self.spec.lease_ms), *listen_connect)
        router = self.children.spawn(name, argv, env=self._env(), stdout=subprocess.PIPE, netns=site.router_ns)
        loop = asyncio.get_running_loop()
        try:
            line = await asyncio.wait_for(loop.run_in_executor(None, router.proc.stdout.readline),
                                          self.spec.ready_timeout_s)
        except TimeoutError:
            line = b""
        if not line.startswith(b"dorl-router ready"):
            raise SwarmError(f"{name} did not start (exit {router.proc.poll()}); see {self.children.log_dir}/{name}.log")
        return router

    def _env(self) -> dict:
        env = dict(os.environ)
        env.pop("DORL_AGENT_ID", None)
        env.update(DORL_ZENOH_USER=self.credentials.user, DORL_ZENOH_PASSWORD=self.credentials.password,
                   TMPDIR=self.tmp)
        return env

    def exited(self) -> list[str]:
        return [c.name for c in self.children.all() if not c.alive()]

    async def close(self) -> None:
        # processes first: a namespace with a process in it outlives `ip netns del`'s name only
        self.children.stop_all()
        if self.relay is not None:
            await self.relay.close()
            self.relay = None
        self.site_b.close()
        self.site_a.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


class _Counters:
    """The kernel's byte counters of every link, from formation to the end."""

    def __init__(self, sites: TwoSites) -> None:
        self.sites = sites
        self.drones = [LinkMeter(sites.site_a.link_bytes), LinkMeter(sites.site_b.link_bytes)]
        self.link_first = (0, 0)

    def start(self) -> None:
        for m in self.drones:
            m.start()
        self.link_first = self.sites.link.bytes_a()

    def wire_bytes(self) -> dict[str, Any]:
        parts = [m.wire_bytes() for m in self.drones]
        out: dict[str, Any] = {"source": "veth"}
        for key in ("router_to_agents", "agents_to_router", "total"):
            out[key] = sum(p[key] for p in parts)
        return out

    def link_bytes(self) -> dict[str, int]:
        a_to_b, b_to_a = self.sites.link.bytes_a()
        a_to_b -= self.link_first[0]
        b_to_a -= self.link_first[1]
        return {"a_to_b": a_to_b, "b_to_a": b_to_a, "total": a_to_b + b_to_a}


async def fly_two_sites(spec: SitesSpec) -> dict[str, Any]:
    """Bring both sites up, fly every seed through router A, take everything down; the report
    of `swarm fly` plus what crossed between the sites."""
    sites = TwoSites(spec)
    try:
        await sites.start()
        counters = _Counters(sites)
        remote = RemoteFlySpec(
            sites.trigger_endpoint, spec.swarm, spec.drones, list(spec.seeds), credentials=sites.credentials,
            method=spec.method, lease_ms=spec.lease_ms, ready_timeout_s=spec.ready_timeout_s,
            episode_timeout_s=spec.episode_timeout_s,
        )
        try:
            report = await fly_remote(remote, on_formed=counters.start)
        except SwarmError as err:
            raise SwarmError(f"{err}; exited: {sites.exited()[:10]}") from None
        comm = report["communication"]
        comm.pop("wire_bytes_note", None)
        comm["wire_bytes"] = await asyncio.to_thread(counters.wire_bytes)
        link = await asyncio.to_thread(counters.link_bytes)
    finally:
        await sites.close()
    report["sites"] = {
        "a": {"drones": sorted(spec.sites[0]), "world": True},
        "b": {"drones": sorted(spec.sites[1]), "world": False},
        "link": {**link, "delay_ms": spec.delay_ms, "shaped_by": sites.shaped_by,
                 "counted": "interface counters of site A's end of the veth between the two routers' "
                            "namespaces (frames, headers included), from formation to the last report"},
    }
    return report
