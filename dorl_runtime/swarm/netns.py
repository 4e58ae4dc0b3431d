"""Agents on separate network hosts: one Linux network namespace per agent, one for the router.

Each agent namespace is joined to the router namespace by its own veth pair, on its own /30
subnet, so every message between two agents really crosses two interfaces (agent → router →
agent) and each agent's link can be cut (`ip link set down`), slowed or made lossy
(`tc qdisc ... netem`) on its own. The orchestrator reaches the router through a Unix socket,
which crosses namespaces and stays off the measured links.

Addresses are 10.213.X.Y inside namespaces this module creates and deletes; nothing is
reachable from outside them. `join_namespaces` links two router namespaces (two sites, see
`swarm/sites.py`) on 10.214.0.0/30, apart from every agent link. Needs root and `ip`/`tc`. `tc netem` needs CONFIG_NET_SCH_NETEM
(`netem_available()` probes it); without it loss is made with a classic-BPF classifier and delay
by a user-space relay (see `Topology.shape`).
"""

from __future__ import annotations

import os
import re
import secrets
import subprocess
from dataclasses import dataclass, field

from dorl_runtime.swarm.wirebytes import iface_bytes

_BASE = (10, 213)
# The names `Topology` gives its namespaces: dr<tag>r (router), dr<tag>a<agent> (agents).
_OWN_NAME = re.compile(r"dr[0-9a-f]{4}(r|a[0-9]{1,9})")


class NetnsError(RuntimeError):
    """A namespace operation failed; the message names the command and what it said."""


def _ip(args: list[str], netns: str | None = None, stdin: str | None = None, check: bool = True) -> str:
    argv = ["ip"] + (["-n", netns] if netns else []) + args
    res = subprocess.run(argv, input=stdin, capture_output=True, text=True, timeout=30)
    if check and res.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {res.stderr.strip() or res.stdout.strip()}")
    return res.stdout


def _tc(args: list[str], netns: str, check: bool = True) -> subprocess.CompletedProcess:
    argv = ["tc", "-n", netns] + args
    res = subprocess.run(argv, capture_output=True, text=True, timeout=30)
    if check and res.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {res.stderr.strip()}")
    return res


def netns_supported() -> bool:
    """True when this process may create namespaces and veth pairs (root with iproute2)."""
    name = f"drprobe{secrets.token_hex(3)}"
    try:
        _ip(["netns", "add", name])
    except (NetnsError, FileNotFoundError, subprocess.TimeoutExpired):
        return False
    try:
        _ip(["link", "add", "p0", "netns", name, "type", "veth", "peer", "name", "p1", "netns", name])
        return True
    except NetnsError:
        return False
    finally:
        _ip(["netns", "del", name], check=False)


_NETEM: bool | None = None


def netem_available() -> bool:
    """Whether the kernel has the netem qdisc (probed once, on a throw-away namespace)."""
    global _NETEM
    if _NETEM is None:
        name = f"drprobe{secrets.token_hex(3)}"
        try:
            _ip(["netns", "add", name])
            _ip(["link", "add", "p0", "netns", name, "type", "veth", "peer", "name", "p1", "netns", name])
            _NETEM = _tc(["qdisc", "add", "dev", "p0", "root", "netem", "delay", "1ms"], name, check=False).returncode == 0
        except (NetnsError, FileNotFoundError):
            _NETEM = False
        finally:
            _ip(["netns", "del", name], check=False)
    return _NETEM


def delete_namespaces(ledger: str) -> list[str]:
    """Delete the namespaces a `Topology.ledger` lists that still exist (their veth ends go with
    them); returns their names. Only names `Topology` makes are touched."""
    try:
        with open(ledger, encoding="utf-8") as f:
            names = [l.strip() for l in f if _OWN_NAME.fullmatch(l.strip())]
    except OSError:
        return []
    gone = []
    for ns in reversed(names):
        if os.path.exists(f"/var/run/netns/{ns}"):
            _ip(["netns", "del", ns], check=False)
            gone.append(ns)
    return gone


@dataclass(frozen=True, slots=True)
class Link:
    agent: int
    netns: str  # the agent's namespace
    router_if: str  # veth end in the router namespace
    agent_addr: str
    router_addr: str


@dataclass
class Topology:
    """Router namespace + one namespace and veth link per agent; a context manager."""

    agents: list[int]
    tag: str = field(default_factory=lambda: secrets.token_hex(2))
    links: dict[int, Link] = field(default_factory=dict)
    # A file that gets each namespace's name before the namespace exists: what a killed owner
    # left behind can be found and deleted by the next one (`delete_namespaces`).
    ledger: str | None = None
    _created: list[str] = field(default_factory=list)

    def _add_netns(self, ns: str) -> None:
        if self.ledger is not None:
            with open(self.ledger, "a", encoding="utf-8") as f:
                f.write(ns + "\n")
        _ip(["netns", "add", ns])
        self._created.append(ns)

    @property
    def router_ns(self) -> str:
        return f"dr{self.tag}r"

    def agent_ns(self, agent: int) -> str:
        return f"dr{self.tag}a{agent}"

    @staticmethod
    def _addresses(slot: int) -> tuple[str, str]:
        if slot >= 64 * 256:
            raise NetnsError("at most 16384 agents on one namespace topology")
        third, fourth = divmod(slot, 64)
        base = f"{_BASE[0]}.{_BASE[1]}.{third}."
        return base + str(fourth * 4 + 1), base + str(fourth * 4 + 2)

    def add_agent(self, agent: int) -> Link:
        slot = len(self.links)
        ns = self.agent_ns(agent)
        rif = f"v{self.tag}{agent}"
        if len(rif) > 15:
            raise NetnsError(f"interface name {rif} too long (agent ids must be < 10^9)")
        raddr, aaddr = self._addresses(slot)
        self._add_netns(ns)
        _ip(["link", "add", rif, "netns", self.router_ns, "type", "veth", "peer", "name", "eth0", "netns", ns])
        _ip(["-batch", "-"], ns, stdin=f"addr add {aaddr}/30 dev eth0\nlink set eth0 up\nlink set lo up\n")
        _ip(["-batch", "-"], self.router_ns, stdin=f"addr add {raddr}/30 dev {rif}\nlink set {rif} up\n")
        link = Link(agent, ns, rif, aaddr, raddr)
        self.links[agent] = link
        return link

    def __enter__(self) -> "Topology":
        try:
            self._add_netns(self.router_ns)
            _ip(["link", "set", "lo", "up"], self.router_ns)
            for a in self.agents:
                self.add_agent(a)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        # Deleting a namespace deletes the veth ends in it; processes must be gone first.
        for ns in reversed(self._created):
            _ip(["netns", "del", ns], check=False)
        self._created.clear()

    # --- faults ---------------------------------------------------------------------------------

    def partition(self, agent: int) -> None:
        """Cut the agent's link: both ends down, nothing passes in either direction."""
        link = self.links[agent]
        _ip(["link", "set", link.router_if, "down"], self.router_ns)
        _ip(["link", "set", "eth0", "down"], link.netns)

    def heal(self, agent: int) -> None:
        link = self.links[agent]
        _ip(["link", "set", link.router_if, "up"], self.router_ns)
        _ip(["link", "set", "eth0", "up"], link.netns)

    def shape(self, agent: int, delay_ms: float = 0.0, loss_pct: float = 0.0) -> str:
        """Slow or thin the agent's link in both directions; returns the method used.

        With netem: `tc qdisc netem delay/loss` on both ends. Without it (CONFIG_NET_SCH_NETEM
        off), loss still happens in the kernel: a classic-BPF classifier on each end's egress
        draws a random number per frame (SKF_AD_RANDOM) and redirects loss_pct % of the frames
        to a veth whose peer is down, where they die. Delay has no in-kernel fallback here;
        `dorl_runtime.swarm.relay` delays the agent's TCP stream in user space instead.
        """
        link = self.links[agent]
        if netem_available():
            spec = ["netem", "delay", f"{delay_ms}ms", "loss", f"{loss_pct}%"]
            _tc(["qdisc", "replace", "dev", link.router_if, "root", *spec], self.router_ns)
            _tc(["qdisc", "replace", "dev", "eth0", "root", *spec], link.netns)
            return "netem"
        if delay_ms > 0:
            raise NetnsError(
                "tc netem is not available in this kernel (CONFIG_NET_SCH_NETEM is off) and this "
                "agent's traffic does not go through a delay relay"
            )
        self._bpf_loss(self.router_ns, link.router_if, loss_pct)
        self._bpf_loss(link.netns, "eth0", loss_pct)
        return "bpf-loss"

    def _bpf_loss(self, netns: str, dev: str, loss_pct: float) -> None:
        # A black hole per namespace: frames redirected to bh0 are dropped (its peer is down).
        if not _ip(["-br", "link", "show", "dev", "dlbh0"], netns, check=False):
            _ip(["link", "add", "dlbh0", "type", "veth", "peer", "name", "dlbh1"], netns)
            _ip(["link", "set", "dlbh0", "up"], netns)
        _tc(["qdisc", "replace", "dev", dev, "clsact"], netns)
        _tc(["filter", "del", "dev", dev, "egress"], netns, check=False)
        keep = int(round((1.0 - loss_pct / 100.0) * 0xFFFFFFFF))
        # ld rand; if A >= keep → match (drop) else no match; classic BPF, run per frame.
        code = f"4,32 0 0 {0xFFFFF038},53 0 1 {keep},6 0 0 {0xFFFFFFFF},6 0 0 0,"
        _tc(["filter", "add", "dev", dev, "egress", "bpf", "bytecode", code,
             "action", "mirred", "egress", "redirect", "dev", "dlbh0"], netns)

    def unshape(self, agent: int) -> None:
        link = self.links[agent]
        for ns, dev in ((self.router_ns, link.router_if), (link.netns, "eth0")):
            _tc(["qdisc", "del", "dev", dev, "root"], ns, check=False)
            _tc(["qdisc", "del", "dev", dev, "clsact"], ns, check=False)

    def link_bytes(self) -> dict[int, tuple[int, int]]:
        """{agent: (bytes router → agent, bytes agent → router)} from the router-side veths."""
        by_if = iface_bytes([l.router_if for l in self.links.values()], self.router_ns)
        return {a: by_if[l.router_if] for a, l in self.links.items() if l.router_if in by_if}


# --- links between two router namespaces (sites) ------------------------------------------------

SITE_LINK_ADDRS = ("10.214.0.1", "10.214.0.2")  # the /30 of the link between two sites' routers


@dataclass(frozen=True, slots=True)
class SiteLink:
    """A veth pair between two namespaces: `if_a` (address `addr_a`) in `ns_a`, `if_b` in `ns_b`."""

    ns_a: str
    if_a: str
    addr_a: str
    ns_b: str
    if_b: str
    addr_b: str

    def bytes_a(self) -> tuple[int, int]:
        """(bytes a → b, bytes b → a), from the counters of a's end: every frame, headers included."""
        got = iface_bytes([self.if_a], self.ns_a)
        if self.if_a not in got:
            raise NetnsError(f"cannot read the counters of {self.if_a} in {self.ns_a}")
        return got[self.if_a]

    def delay(self, delay_ms: float) -> None:
        """netem delay on both ends: each direction arrives `delay_ms` later (raises NetnsError
        where the kernel has no netem; `netem_available()` says so beforehand)."""
        for ns, dev in ((self.ns_a, self.if_a), (self.ns_b, self.if_b)):
            _tc(["qdisc", "replace", "dev", dev, "root", "netem", "delay", f"{delay_ms}ms"], ns)


def join_namespaces(ns_a: str, ns_b: str, if_a: str = "site-b", if_b: str = "site-a",
                    addrs: tuple[str, str] = SITE_LINK_ADDRS) -> SiteLink:
    """One veth pair between two existing namespaces, addressed on a /30 and up. It goes away
    with either namespace."""
    _ip(["link", "add", if_a, "netns", ns_a, "type", "veth", "peer", "name", if_b, "netns", ns_b])
    _ip(["-batch", "-"], ns_a, stdin=f"addr add {addrs[0]}/30 dev {if_a}\nlink set {if_a} up\n")
    _ip(["-batch", "-"], ns_b, stdin=f"addr add {addrs[1]}/30 dev {if_b}\nlink set {if_b} up\n")
    return SiteLink(ns_a, if_a, addrs[0], ns_b, if_b, addrs[1])
