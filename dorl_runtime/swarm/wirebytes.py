"""Bytes that really crossed the network, read from the kernel.

Two sources, both without touching the traffic:

- TCP socket counters (`ss -tinH`): for every established socket on the router's port, the
  kernel's `bytes_acked` (router → agent) and `bytes_received` (agent → router). These include
  Zenoh's framing, keep-alives and liveliness, but not TCP/IP headers.
- Interface counters (`/sys/class/net/IF/statistics/{tx,rx}_bytes`) of the veth links when
  agents live in network namespaces: every byte of every frame, headers included.

A socket disappears when its agent dies, so `TcpMeter` polls and keeps the last value it saw of
every socket: the run's total is the sum of (last − first) over all sockets that ever existed.
Given a way to name a process (`classify`), it also tells whose link each socket is — the
client's side of the connection (`ss -tnpH`, `dport`) says which process holds it — and sums
the bytes by link: the drones', the world's, the learner's.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field

_PEER = re.compile(r"^\s*\d+\s+\d+\s+(\S+)\s+(\S+)")
_COUNTER = re.compile(r"\b(bytes_acked|bytes_received):(\d+)")
_PID = re.compile(r"\bpid=(\d+)")


def parse_ss(text: str) -> dict[str, tuple[int, int]]:
    """{peer address: (bytes sent and acked, bytes received)} from `ss -tinH` output."""
    out: dict[str, tuple[int, int]] = {}
    peer = None
    for line in text.splitlines():
        m = _PEER.match(line)
        if m and not line.startswith(("\t", " \t")) and ":" in m.group(2):
            peer = m.group(2)
            out.setdefault(peer, (0, 0))
        counters = dict((k, int(v)) for k, v in _COUNTER.findall(line))
        if peer is not None and counters:
            sent, recv = out[peer]
            out[peer] = (counters.get("bytes_acked", sent), counters.get("bytes_received", recv))
    return out


def _in_ns(argv: list[str], netns: str | None) -> list[str]:
    return ["ip", "netns", "exec", netns, *argv] if netns else argv


def tcp_sockets(port: int, netns: str | None = None) -> dict[str, tuple[int, int]]:
    res = subprocess.run(
        _in_ns(["ss", "-tinH", "state", "established", f"( sport = :{port} )"], netns),
        capture_output=True, text=True, timeout=10,
    )
    return parse_ss(res.stdout) if res.returncode == 0 else {}


def sum_by_link(first: dict, last: dict, label: Callable) -> dict[str, dict[str, int]]:
    """{label: bytes router → it, it → router, both} of (last − first) per counter, summed by
    `label(counter key)`."""
    out: dict[str, dict[str, int]] = {}
    for key, (tx, rx) in last.items():
        ftx, frx = first.get(key, (0, 0))
        row = out.setdefault(label(key), {"router_to": 0, "to_router": 0, "total": 0})
        row["router_to"] += tx - ftx
        row["to_router"] += rx - frx
        row["total"] += tx - ftx + rx - frx
    return out


def parse_owners(text: str) -> dict[str, int]:
    """{local address: pid} from `ss -tnpH` output (the process that holds each socket)."""
    out = {}
    for line in text.splitlines():
        m, pid = _PEER.match(line), _PID.search(line)
        if m and pid:
            out[m.group(1)] = int(pid.group(1))
    return out


def tcp_owners(port: int, netns: str | None = None) -> dict[str, int]:
    """{client address: pid} of the connections to a local port, from the clients' side."""
    res = subprocess.run(
        _in_ns(["ss", "-tnpH", "state", "established", f"( dport = :{port} )"], netns),
        capture_output=True, text=True, timeout=10,
    )
    return parse_owners(res.stdout) if res.returncode == 0 else {}


@dataclass
class TcpMeter:
    """Polls the router's sockets; `total()` is (bytes to agents, bytes from agents).
    `classify(pid)`: the link a client process's socket counts for ("drones", "world", ...)."""

    port: int
    netns: str | None = None
    classify: Callable[[int], str | None] | None = None
    first: dict[str, tuple[int, int]] = field(default_factory=dict)
    last: dict[str, tuple[int, int]] = field(default_factory=dict)
    links: dict[str, str] = field(default_factory=dict)  # peer address → whose link

    def start(self) -> None:
        self.first = tcp_sockets(self.port, self.netns)
        self.last = dict(self.first)
        self._name_links()

    def poll(self) -> None:
        for peer, value in tcp_sockets(self.port, self.netns).items():
            self.first.setdefault(peer, (0, 0))  # a socket born during the run starts at 0
            self.last[peer] = value
        self._name_links()

    def _name_links(self) -> None:
        if self.classify is None:
            return
        for peer, pid in tcp_owners(self.port, self.netns).items():
            if peer not in self.links and (label := self.classify(pid)) is not None:
                self.links[peer] = label

    def by_link(self) -> dict[str, dict[str, int]]:
        return sum_by_link(self.first, self.last, lambda peer: self.links.get(peer, "other"))

    def total(self) -> tuple[int, int]:
        sent = sum(self.last[p][0] - self.first.get(p, (0, 0))[0] for p in self.last)
        recv = sum(self.last[p][1] - self.first.get(p, (0, 0))[1] for p in self.last)
        return sent, recv

    def wire_bytes(self) -> dict[str, int | str]:
        """A run's `RunReport.wire_bytes`, after one last poll."""
        self.poll()
        sent, recv = self.total()
        out = {"source": "tcp", "router_to_agents": sent, "agents_to_router": recv, "total": sent + recv}
        if self.classify is not None:
            out["by_link"] = self.by_link()
        return out


@dataclass
class LinkMeter:
    """Counts the bytes on the agents' veth links (agents on namespaces); `link_bytes` reads
    {agent: (bytes router → agent, bytes agent → router)}, as `netns.Topology.link_bytes`."""

    link_bytes: Callable[[], dict[int, tuple[int, int]]]
    label: Callable[[int], str] | None = None  # whose link a link id is ("drones", "learner")
    first: dict[int, tuple[int, int]] = field(default_factory=dict)

    def start(self) -> None:
        self.first = self.link_bytes()

    def poll(self) -> None:
        pass  # interface counters only grow: the difference at the end is the run's

    def wire_bytes(self) -> dict[str, int | str]:
        last = self.link_bytes()
        tx = sum(last[a][0] - self.first.get(a, (0, 0))[0] for a in last)
        rx = sum(last[a][1] - self.first.get(a, (0, 0))[1] for a in last)
        out = {"source": "veth", "router_to_agents": tx, "agents_to_router": rx, "total": tx + rx}
        if self.label is not None:
            out["by_link"] = sum_by_link(self.first, last, self.label)
        return out


def iface_bytes(names: list[str], netns: str | None = None) -> dict[str, tuple[int, int]]:
    """{interface: (tx_bytes, rx_bytes)} of interfaces in one namespace."""
    if not names:
        return {}
    paths = []
    for n in names:
        paths += [f"/sys/class/net/{n}/statistics/tx_bytes", f"/sys/class/net/{n}/statistics/rx_bytes"]
    res = subprocess.run(_in_ns(["cat", *paths], netns), capture_output=True, text=True, timeout=10)
    values = [int(v) for v in res.stdout.split()]
    if len(values) != 2 * len(names):
        return {}
    return {n: (values[2 * i], values[2 * i + 1]) for i, n in enumerate(names)}
