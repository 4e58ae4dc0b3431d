"""Every Zenoh setting the swarm uses, in one place.

Routers and agents build their `zenoh.Config` here and nowhere else, so the choices that matter
for a swarm are made once:

- agents run in **client** mode against a router: peers would gossip into a full mesh, and a
  tree protocol wants every byte to go through links we can count;
- multicast scouting and gossip are off: a swarm is joined by naming a router, never by
  whoever happens to answer on the LAN;
- the link **lease** is short (1 s by default, keep-alive every lease/4) so that a killed,
  frozen or cut-off agent disappears from liveliness in about a second;
- user/password authentication (`transport/auth/usrpwd`) is on whenever credentials are given;
  a router with a dictionary file refuses every session that does not present an entry of it;
- TLS is optional: give a CA (and, on a router, a certificate and key) and use `tls/` endpoints;
- a router may enforce roles (`access_control`, built by agent/roles.py): per user and key
  expression, who may put, declare, query or reply.

The keys were checked against zenoh 1.x's DEFAULT_CONFIG (see tests/test_zenoh_config.py,
which opens real sessions with them).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

DEFAULT_LEASE_MS = 1000
TX_QUEUE_BATCHES = 16
ENV_USER = "DORL_ZENOH_USER"
ENV_PASSWORD = "DORL_ZENOH_PASSWORD"


@dataclass(frozen=True, slots=True)
class Credentials:
    """The swarm's user/password (Zenoh usrpwd authentication)."""

    user: str
    password: str

    def __post_init__(self) -> None:
        for what, value in (("user", self.user), ("password", self.password)):
            if not value or ":" in value or "\n" in value:
                raise ValueError(f"credential {what} must be non-empty without ':' or newlines")

    @classmethod
    def from_sources(
        cls, user: str | None, password: str | None, password_file: str | None
    ) -> "Credentials | None":
        """Flags first, then DORL_ZENOH_USER / DORL_ZENOH_PASSWORD; None when neither is set."""
        user = user or os.environ.get(ENV_USER)
        if password_file:
            password = Path(password_file).read_text(encoding="utf-8").strip()
        password = password or os.environ.get(ENV_PASSWORD)
        if not user and not password:
            return None
        if not user or not password:
            raise ValueError("authentication needs both a user and a password")
        return cls(user, password)

    def write_dictionary(self, path: Path) -> Path:
        """The router's dictionary file: one `user:password` per line, readable by owner only."""
        path.write_text(f"{self.user}:{self.password}\n", encoding="utf-8")
        path.chmod(0o600)
        return path


@dataclass(frozen=True, slots=True)
class TlsFiles:
    """PEM files for `tls/` endpoints: the CA every side trusts, and a router's own cert/key."""

    root_ca: str
    certificate: str | None = None
    private_key: str | None = None


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    mode: Literal["router", "client", "peer"]
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = DEFAULT_LEASE_MS
    credentials: Credentials | None = None
    dictionary_file: str | None = None
    tls: TlsFiles | None = None
    connect_timeout_ms: int = 5000  # a client keeps retrying its router this long at open
    access_control: dict | None = None  # a router's role rules (agent/roles.py)
    extra: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.lease_ms < 100:
            raise ValueError(f"lease_ms={self.lease_ms} is too short (>= 100 ms)")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client needs at least one --connect endpoint (a router)")
        for ep in self.listen + self.connect:
            proto, sep, rest = ep.partition("/")
            if not sep or proto not in ("tcp", "tls", "udp", "quic", "unixsock-stream") or not rest:
                raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT or tls/HOST:PORT")


def _put(conf, key: str, value: object) -> None:
    conf.insert_json5(key, json.dumps(value))


def build_config(opts: ZenohOptions):
    """A `zenoh.Config` for these options."""
    conf = zenoh.Config()
    _put(conf, "mode", opts.mode)
    if opts.listen:
        _put(conf, "listen/endpoints", list(opts.listen))
    if opts.connect:
        _put(conf, "connect/endpoints", list(opts.connect))
    # Joining is explicit (a router endpoint); no multicast discovery, no mesh-building gossip.
    _put(conf, "scouting/multicast/enabled", False)
    _put(conf, "scouting/gossip/enabled", opts.mode == "router")
    # A router's open otherwise waits out scouting/delay (500 ms) for sessions to scout, and
    # none can come with multicast off: every swarm's start paid it. A router joining others
    # (--connect) keeps the wait, so that it says it is ready once it has had time to join them.
    if opts.mode == "router" and not opts.connect:
        _put(conf, "scouting/delay", 0)
    _put(conf, "transport/link/tx/lease", int(opts.lease_ms))
    # No shared memory between processes of one machine: Zenoh 1.x otherwise hands messages over
    # 3 KB to local peers through /dev/shm, and those bytes never cross the links whose traffic
    # the swarm reports (measured: wire bytes undercounted, and varying between identical runs).
    _put(conf, "transport/shared_memory/enabled", False)
    # keep_alive is a divisor of the lease: 4 messages per lease on an idle link.
    _put(conf, "transport/link/tx/keep_alive", 4)
    # Deeper transmit queues (batches) than the default 2: a router fans a burst of U − 1 shares
    # or reports out to one link at once, and with 2 batches those bursts lost messages.
    for prio in ("data_high", "data", "data_low"):
        _put(conf, f"transport/link/tx/queue/size/{prio}", TX_QUEUE_BATCHES)
    if opts.credentials is not None:
        _put(conf, "transport/auth/usrpwd/user", opts.credentials.user)
        _put(conf, "transport/auth/usrpwd/password", opts.credentials.password)
    if opts.dictionary_file is not None:
        _put(conf, "transport/auth/usrpwd/dictionary_file", str(opts.dictionary_file))
    if opts.tls is not None:
        _put(conf, "transport/link/tls/root_ca_certificate", opts.tls.root_ca)
        if opts.tls.certificate:
            _put(conf, "transport/link/tls/listen_certificate", opts.tls.certificate)
        if opts.tls.private_key:
            _put(conf, "transport/link/tls/listen_private_key", opts.tls.private_key)
    if opts.access_control is not None:
        _put(conf, "access_control", opts.access_control)
    if opts.mode == "client":
        # A client that cannot reach its router fails fast at open; it reconnects on its own
        # afterwards (after a freeze or a healed partition) and redeclares its tokens.
        _put(conf, "connect/timeout_ms", max(0, int(opts.connect_timeout_ms)))
    for key, value in opts.extra.items():
        _put(conf, key, value)
    return conf


def open_session(opts: ZenohOptions):
    """Open a session; `with open_session(opts) as s:` closes it on every path."""
    return zenoh.open(build_config(opts))
