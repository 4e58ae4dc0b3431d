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

The two-site swarm also trains (`train_two_sites`, `swarm train`'s orchestrator, swarm/train.py,
on these processes): the learner runs beside the router of one site — B by default, so that the
transitions of site A's drones and the weights they install cross the link — and in `--sync`
mode the run learns exactly what `dorl train` learns, the delay notwithstanding. Then the link
also carries the transitions of the other site's drones to the learner, each new version of
the weights to them, and the learner's reports to the trigger.

    report = await train_two_sites(TrainSpec(swarm=SwarmSpec(None, [0, 1, 2, 3], EposConfig(), agent_args=[
                                                 "--method", "do-rl", "--train", ...]), episodes=4, seed=0,
                                             envs=2, mode="sync", world_args=[...], learner_args=[...]),
                                   sites=([0, 2], [1, 3]), delay_ms=20)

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
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dorl_runtime.agent import roles
from dorl_runtime.agent.zconf import Credentials
from dorl_runtime.swarm.children import Child, Children, agent_command, dorl_command
from dorl_runtime.swarm.fly_remote import RemoteFlySpec, fly_remote
from dorl_runtime.swarm.netns import SiteLink, Topology, join_namespaces, netem_available
from dorl_runtime.swarm.processes import NETNS_LEDGER, NETNS_ROUTER_PORT, OWNER_FILE, RELAY_PORT, owner_record, reap_dead_runs
from dorl_runtime.swarm.relay import DelayRelay
from dorl_runtime.swarm.spec import SwarmError
from dorl_runtime.swarm.train import TrainSpec, swarm_train
from dorl_runtime.swarm.wirebytes import LinkMeter

SITE_NAMES = ("a", "b")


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
        """Both routers, the world and every drone (a flying swarm)."""
        await self.start_routers()
        self.spawn_world(self.spec.world_args)
        self.spawn_drones()

    async def start_routers(self, on_up: Callable[[], None] | None = None) -> None:
        """The namespaces, the site link (delayed) and both routers, up and joined; `on_up` runs
        once both serve, before the wait for the fork server."""
        spec = self.spec
        # before any Zenoh session of ours; its imports run while the namespaces and routers start
        self.children.start_forkserver(self._env(None), spec.ready_timeout_s)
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
        # Both routers enforce the swarm's roles (agent/roles.py): A knows router B as a user, B
        # trusts the site link's interface (the link it opened to A carries no user of B's).
        everyone = roles.swarm_users(range(spec.drones))
        await self._router("router-a", self.site_a, ["--listen", f"tcp/0.0.0.0:{port}",
                                                     "--listen", self.trigger_endpoint],
                           everyone + [f"{roles.ROUTER_PREFIX}b"], None)
        await self._router("router-b", self.site_b, ["--listen", f"tcp/0.0.0.0:{port}", "--connect", upstream,
                                                     "--trust-interface", self.link.if_b],
                           everyone, f"{roles.ROUTER_PREFIX}b")
        if on_up is not None:
            on_up()
        await asyncio.to_thread(self.children.wait_forkserver)  # the drones come next

    def spawn_world(self, args: list[str]) -> Child:
        """The world service beside router A, with `args` (--config/--set, and --state/--incarnation
        when the orchestrator restarts it)."""
        return self._beside_router("world", "a", dorl_command("world", *self._joining(), *args), roles.WORLD)

    def spawn_drones(self) -> None:
        spec = self.spec
        batch = []
        for site in (self.site_a, self.site_b):
            for drone, link in site.links.items():
                argv = agent_command("--id", str(drone), "--swarm", spec.swarm,
                                     "--connect", f"tcp/{link.router_addr}:{NETNS_ROUTER_PORT}",
                                     "--lease-ms", str(spec.lease_ms), *spec.agent_args)
                batch.append((f"drone-{drone}", argv, self._env(roles.agent_user(drone)), link.netns))
        self.children.spawn_many(batch, fork=True)  # forked into each drone's namespace when the server runs

    def _joining(self) -> list[str]:
        """The options of a service beside a router: the swarm, that router, the lease."""
        return ["--swarm", self.spec.swarm, "--connect", f"tcp/127.0.0.1:{NETNS_ROUTER_PORT}",
                "--lease-ms", str(self.spec.lease_ms)]

    def _beside_router(self, name: str, site: str, argv: list[str], user: str) -> Child:
        ns = {"a": self.site_a, "b": self.site_b}[site].router_ns
        return self.children.spawn(name, argv, env=self._env(user), netns=ns)

    def world(self) -> Child | None:
        return self.children.get("world")

    @property
    def forks(self) -> bool:
        """The world of two sites is spawned beside router A as soon as the routers serve, not forked."""
        return False

    def agent(self, drone: int) -> Child | None:
        return self.children.get(f"drone-{drone}")

    async def _router(self, name: str, site: Topology, listen_connect: list[str], users: list[str],
                      user: str | None) -> Child:
        """Router `name` of `site`, enforcing the roles of `users`; `user`: its own, where it
        logs in to another router."""
        dictionary = roles.write_dictionary(Path(self.tmp) / f"{name}-users.txt", self.credentials, self.spec.swarm,
                                            users)
        argv = dorl_command("router", "--lease-ms", str(self.spec.lease_ms), *listen_connect,
                            "--auth-file", str(dictionary), "--roles", self.spec.swarm)
        router = self.children.spawn(name, argv, env=self._env(user), stdout=subprocess.PIPE, netns=site.router_ns)
        loop = asyncio.get_running_loop()
        try:
            line = await asyncio.wait_for(loop.run_in_executor(None, router.proc.stdout.readline),
                                          self.spec.ready_timeout_s)
        except TimeoutError:
            line = b""
        dictionary.unlink(missing_ok=True)  # read at the router's start: no passwords left on disk
        if not line.startswith(b"dorl-router ready"):
            raise SwarmError(f"{name} did not start (exit {router.proc.poll()}); see {self.children.log_dir}/{name}.log")
        return router

    def credentials_for(self, user: str) -> Credentials:
        """Role `user`'s credentials in this swarm (agent/roles.py)."""
        return roles.role_credentials(self.credentials, self.spec.swarm, user)

    def _env(self, user: str | None) -> dict:
        """A child's environment: role `user`'s credentials only (none: a router that logs in nowhere)."""
        env = dict(os.environ)
        for name in ("DORL_AGENT_ID", "DORL_ZENOH_USER", "DORL_ZENOH_PASSWORD"):
            env.pop(name, None)
        if user is not None:
            creds = self.credentials_for(user)
            env.update(DORL_ZENOH_USER=creds.user, DORL_ZENOH_PASSWORD=creds.password)
        env["TMPDIR"] = self.tmp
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


class TrainingSites(TwoSites):
    """Two sites as the processes of a learning swarm: the interface of swarm/train.py's
    TrainingProcesses that `swarm_train` drives, with the learner beside the router of
    `learner_site` (its link to that router is the namespace's loopback, so what it exchanges
    with the drones of the other site is what crosses the site link). No fault plan: the
    injector acts on the links of one topology."""

    def __init__(self, spec: SitesSpec, learner_site: str = "b") -> None:
        if learner_site not in SITE_NAMES:
            raise ValueError(f"learner_site={learner_site!r}: choose one of {', '.join(SITE_NAMES)}")
        super().__init__(spec)
        self.learner_site = learner_site
        self.counters: _Counters | None = None

    @property
    def router_socket(self) -> str:
        return self.trigger_endpoint

    async def start_router(self, on_up: Callable[[], None] | None = None) -> None:
        await self.start_routers(on_up)

    def spawn_agents(self) -> None:
        self.spawn_drones()

    def spawn_learner(self, args: list[str]) -> Child:
        return self._beside_router("learner", self.learner_site, dorl_command("learner", *self._joining(), *args),
                                   roles.LEARNER)

    def learner(self) -> Child | None:
        return self.children.get("learner")

    def wire_meter(self) -> _Counters:
        self.counters = _Counters(self)
        return self.counters

    def stop_children(self) -> None:
        self.children.stop_all()


class _Counters:
    """The kernel's byte counters of every link, from formation to the end; `wire_bytes` (the
    drones' links) also keeps the site link's count in `link`, read at the same moment."""

    def __init__(self, sites: TwoSites) -> None:
        self.sites = sites
        self.drones = [LinkMeter(sites.site_a.link_bytes), LinkMeter(sites.site_b.link_bytes)]
        self.link_first = (0, 0)
        self.link: dict[str, int] | None = None

    def start(self) -> None:
        for m in self.drones:
            m.start()
        self.link_first = self.sites.link.bytes_a()

    def wire_bytes(self) -> dict[str, Any]:
        parts = [m.wire_bytes() for m in self.drones]
        self.link = self.link_bytes()
        out: dict[str, Any] = {"source": "veth"}
        for key in ("router_to_agents", "agents_to_router", "total"):
            out[key] = sum(p[key] for p in parts)
        return out

    def link_bytes(self) -> dict[str, int]:
        a_to_b, b_to_a = self.sites.link.bytes_a()
        a_to_b -= self.link_first[0]
        b_to_a -= self.link_first[1]
        return {"a_to_b": a_to_b, "b_to_a": b_to_a, "total": a_to_b + b_to_a}


def _sites_report(spec: SitesSpec, sites: TwoSites, link: dict[str, int], until: str,
                  learner_site: str | None = None) -> dict[str, Any]:
    """The report's `sites`: who ran where, and what crossed the link from formation to `until`."""
    out: dict[str, Any] = {}
    for name, drones, topo in zip(SITE_NAMES, spec.sites, (sites.site_a, sites.site_b)):
        out[name] = {"drones": sorted(drones), "world": name == "a",
                     "namespaces": [topo.router_ns, *(topo.agent_ns(d) for d in sorted(drones))]}
        if learner_site is not None:
            out[name]["learner"] = name == learner_site
    out["link"] = {**link, "delay_ms": spec.delay_ms, "shaped_by": sites.shaped_by,
                   "counted": "interface counters of site A's end of the veth between the two routers' "
                              f"namespaces (frames, headers included), from formation to {until}"}
    return out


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
    finally:
        await sites.close()
    report["sites"] = _sites_report(spec, sites, counters.link, "the last report")
    return report


def sites_of_training(spec: TrainSpec, sites: tuple[list[int], list[int]], delay_ms: float) -> SitesSpec:
    """The two sites a training swarm's processes run on: its drones split as `sites`, its
    drones' and world's arguments, its swarm name, lease and bounds."""
    sw = spec.swarm
    if sw.faults is not None and sw.faults.faults:
        raise ValueError("a fault plan on two sites is not supported: its injector acts on one topology's links")
    if sorted(sites[0] + sites[1]) != sorted(sw.agents):
        raise ValueError(f"sites={sites}: must split the swarm's drones {sorted(sw.agents)}, each once")
    return SitesSpec(sites=sites, seeds=[], method="do-rl", delay_ms=delay_ms, lease_ms=sw.lease_ms,
                     agent_args=["--epos-timeout", str(sw.epos_timeout_s), *sw.agent_args],
                     world_args=list(spec.world_args), ready_timeout_s=sw.ready_timeout_s,
                     episode_timeout_s=spec.episode_timeout_s, log_dir=sw.log_dir, swarm=sw.swarm)


async def train_two_sites(spec: TrainSpec, sites: tuple[list[int], list[int]], delay_ms: float = 20.0,
                          learner_site: str = "b") -> dict[str, Any]:
    """Train `spec` on two sites (the world at A, the learner at `learner_site`), triggered
    through router A; `swarm_train`'s report plus what crossed between the sites."""
    site_spec = sites_of_training(spec, sites, delay_ms)
    processes = TrainingSites(site_spec, learner_site)
    if spec.swarm.credentials is not None:
        processes.credentials = spec.swarm.credentials
    try:
        report = await swarm_train(spec, processes)
    finally:
        await processes.close()  # swarm_train closes it too; this covers a failure before it starts
    report["sites"] = _sites_report(site_spec, processes, processes.counters.link,
                                    "the learner's last update", learner_site)
    return report
