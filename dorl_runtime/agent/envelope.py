"""The envelope every swarm payload travels in, and its validation.

    msgpack array: ["dorl", version, swarm, kind, sender, incarnation, run, epoch, view, iteration, body]

The envelope carries what the runtime needs to route and fence a message — which swarm, who
sent it, which run and which view (epoch number and member-set digest) it belongs to — and an opaque `body` (the EPOS wire
encoding for EPOS messages, a msgpack map for control and reports). Anything that arrives on a
key an agent listens to goes through `open_envelope` first: a payload that is too big, is not
msgpack, is not an envelope, has another schema version or comes from another swarm raises
`EnvelopeRejected` with a short reason that the agent logs and counts. Remote input never raises
anything else.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import msgpack

MAGIC = "dorl"
VERSION = 1
MAX_PAYLOAD = 1 << 20  # 1 MiB: a subtree sum of 1 920 counts is a few KB


class Kind(IntEnum):
    EPOS = 1
    SHARE = 2
    CTL = 3
    REPORT = 4
    VIEW = 5  # view agreement after a failure (sync to the new root, resume from it)
    WORLD = 6  # between a drone and the world service: episode starts, flights, readings
    LEARN = 7  # between drones and the learner service: transitions, weights (agent/learning_protocol.py)
    WELCOME = 8  # a member to a drone the swarm takes back mid-episode (agent/flight.py)


_KINDS = {k.value: k for k in Kind}


class EnvelopeRejected(Exception):
    """A remote payload was refused; `reason` is a short, countable label.

    Raised for the envelope and for what it carries (a body, a run or view that does not fit);
    the EPOS core's own `messages.Rejected` is an effect, not this exception.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, slots=True)
class Envelope:
    swarm: str
    kind: Kind
    sender: str
    incarnation: int
    run: int
    epoch: int
    view: str
    iteration: int
    body: bytes

    def encode(self) -> bytes:
        return pack_envelope(self.swarm, self.kind, self.sender, self.incarnation, self.run, self.epoch,
                             self.view, self.iteration, self.body)


def pack_envelope(swarm: str, kind: Kind, sender: str, incarnation: int, run: int, epoch: int, view: str,
                  iteration: int, body: bytes) -> bytes:
    """`Envelope(...).encode()` without building the Envelope (every message an agent sends)."""
    return msgpack.packb([MAGIC, VERSION, swarm, int(kind), sender, incarnation, run, epoch, view, iteration, body],
                         use_bin_type=True)


def _int(value, name: str, lo: int = -1, hi: int = 2**63 - 1) -> int:
    if type(value) is not int or not lo <= value <= hi:
        raise EnvelopeRejected("bad-field", f"{name}={value!r:.40}")
    return value


def open_envelope(payload: bytes, swarm: str, max_payload: int = MAX_PAYLOAD) -> Envelope:
    """Decode and check one payload; raises EnvelopeRejected, never anything else."""
    if len(payload) > max_payload:
        raise EnvelopeRejected("oversized", f"{len(payload)} bytes > {max_payload}")
    try:
        obj = msgpack.unpackb(
            payload, raw=False, use_list=True, strict_map_key=True,
            max_bin_len=max_payload, max_str_len=1024, max_array_len=64, max_map_len=64,
        )
    except Exception as err:  # msgpack raises many types on garbage; all mean the same here
        raise EnvelopeRejected("not-msgpack", type(err).__name__) from None
    if not isinstance(obj, list) or len(obj) != 11 or obj[0] != MAGIC:
        raise EnvelopeRejected("not-envelope", f"{type(obj).__name__}")
    _, version, env_swarm, kind, sender, inc, run, epoch, view, iteration, body = obj
    if version != VERSION:
        raise EnvelopeRejected("schema-version", f"{version!r:.20} != {VERSION}")
    if env_swarm != swarm:
        raise EnvelopeRejected("wrong-swarm", f"{env_swarm!r:.40}")
    try:
        kind = _KINDS[kind]  # what Kind(kind) finds (its members by value), without Enum's call path
    except (KeyError, TypeError):
        raise EnvelopeRejected("bad-kind", f"{kind!r:.20}") from None
    if not isinstance(sender, str) or not 0 < len(sender) <= 64:
        raise EnvelopeRejected("bad-field", "sender")
    if not isinstance(body, bytes):
        raise EnvelopeRejected("bad-field", "body")
    if not isinstance(view, str) or len(view) > 32:
        raise EnvelopeRejected("bad-field", "view")
    return Envelope(
        env_swarm, kind, sender, _int(inc, "incarnation", 0), _int(run, "run"),
        _int(epoch, "epoch", 0), view, _int(iteration, "iteration"), body,
    )


def pack_map(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack_map(body: bytes, required: dict[str, type]) -> dict:
    """A control/report body: a msgpack map with the required fields of the given types."""
    try:
        obj = msgpack.unpackb(body, raw=False, strict_map_key=False)
    except Exception as err:
        raise EnvelopeRejected("bad-body", type(err).__name__) from None
    if not isinstance(obj, dict):
        raise EnvelopeRejected("bad-body", "not a map")
    for name, typ in required.items():
        if not isinstance(obj.get(name), typ) or (typ is int and isinstance(obj.get(name), bool)):
            raise EnvelopeRejected("bad-body", f"field {name!r} missing or not {typ.__name__}")
    return obj
