"""What drones and the world service say to each other, defined once for both sides.

The world service (`dorl world`) stands in for physics in a simulated swarm: it holds the true
traffic, starts episodes and answers each drone's sensors. A real swarm has no such service —
its drones' cameras read the street. So these are the only messages in which a drone's own flight
appears, and they go to the world alone (a Zenoh query is answered to the querier only); what
drones tell one another is aggregates (EPOS responses, the observation round's sums).

Every message is a msgpack map in an `Envelope` of kind `WORLD`; arrays travel as raw
little-endian bytes with their dtype fixed here, never pickled.

    EpisodeStart  world → all drones (put on world/episode)
        episode, seed, start (absolute period), periods, drones (ids flying),
        history (K×N×S float64: what the swarm knew of the K periods before `start`),
        coef (N×(K+1) float64: the public prediction model), shape [K, N, S]
    Flight        drone → world (the payload of a get on world/sense)
        episode, t, origin, dest, cost (battery fraction), ones (int32 flat n·S+s), visits (int64)
    Readings      world → that drone (the reply): episode, t, values (float64, one per `ones`)
    Rejoin        drone → world (on world/sense too): the swarm took it back from period t of episode
    Whereabouts   world → that drone (the reply): episode, t, station, start (the EpisodeStart's body)
    WorldRefusal  world → that drone (the reply instead): episode, t, reason
    WorldCommand  orchestrator → world (put on world/ctl): {"cmd": "episode", "episode", "seed"} | {"cmd": "stop"}

`from_body` raises `EnvelopeRejected("bad-body", detail)` naming the field for anything that is
not a well-formed message, so a receiver counts it and carries on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dorl_runtime.agent.body_fields import (
    array_field, float_field, int_field, ints_field, pack_body, unpack_body,
)
from dorl_runtime.agent.envelope import EnvelopeRejected

WORLD_SENDER = "world"  # the envelope sender of everything the world service sends
MAX_CELL_MINUTES = 1 << 20  # N·S of the largest grid accepted (a 64×64 grid of 60 minutes is 245 760)


def _unpack(body: bytes, what: str) -> dict:
    return unpack_body(body, what, max_bin=64 << 20)


def _raise_if_refused(obj: dict) -> None:
    """A world reply that is a refusal (`refusal_body`) instead of what was asked."""
    if "reason" in obj:
        raise EnvelopeRejected("world-refused", str(obj.get("reason"))[:120])


@dataclass(frozen=True, eq=False)
class EpisodeStart:
    episode: int
    seed: int
    start: int
    periods: int
    drones: tuple[int, ...]
    history: np.ndarray  # (K, N, S) float64
    coef: np.ndarray  # (N, K + 1) float64

    def to_body(self) -> bytes:
        K, N, S = self.history.shape
        return pack_body({
            "episode": self.episode, "seed": self.seed, "start": self.start, "periods": self.periods,
            "drones": list(self.drones), "shape": [K, N, S],
            "history": np.ascontiguousarray(self.history, dtype="<f8").tobytes(),
            "coef": np.ascontiguousarray(self.coef, dtype="<f8").tobytes(),
        })

    @classmethod
    def from_body(cls, body: bytes) -> EpisodeStart:
        w = "episode-start"
        obj = _unpack(body, w)
        shape = obj.get("shape")
        if (not isinstance(shape, list) or len(shape) != 3 or not all(type(x) is int and x > 0 for x in shape)
                or shape[0] > 64 or shape[1] * shape[2] > MAX_CELL_MINUTES):
            raise EnvelopeRejected("bad-body", f"{w}.shape={shape!r:.40}")
        K, N, S = shape
        return cls(
            episode=int_field(obj, "episode", w), seed=int_field(obj, "seed", w), start=int_field(obj, "start", w),
            periods=int_field(obj, "periods", w, 1, 10_000), drones=ints_field(obj, "drones", w),
            history=array_field(obj, "history", w, "<f8", K * N * S).reshape(K, N, S),
            coef=array_field(obj, "coef", w, "<f8", N * (K + 1)).reshape(N, K + 1),
        )


@dataclass(frozen=True, eq=False)
class Flight:
    """One drone's flight of period t: what its sensors will read and what the world records."""

    episode: int
    t: int
    origin: int
    dest: int
    cost: float
    ones: np.ndarray  # int32 flat indices n·S + s of the cell-minutes sensed
    visits: np.ndarray  # int64 cells visited, in order

    def to_body(self) -> bytes:
        return pack_body({
            "episode": self.episode, "t": self.t, "origin": self.origin, "dest": self.dest,
            "cost": float(self.cost),
            "ones": np.ascontiguousarray(self.ones, dtype="<i4").tobytes(),
            "visits": np.ascontiguousarray(self.visits, dtype="<i8").tobytes(),
        })

    @classmethod
    def from_body(cls, body: bytes) -> Flight:
        w = "flight"
        obj = _unpack(body, w)
        ones = array_field(obj, "ones", w, "<i4")
        visits = array_field(obj, "visits", w, "<i8")
        if ones.size > MAX_CELL_MINUTES or visits.size > 4096:
            raise EnvelopeRejected("bad-body", f"{w}: too many cell-minutes or visits")
        return cls(
            episode=int_field(obj, "episode", w), t=int_field(obj, "t", w), origin=int_field(obj, "origin", w),
            dest=int_field(obj, "dest", w), cost=float_field(obj, "cost", w), ones=ones, visits=visits,
        )


@dataclass(frozen=True, eq=False)
class Readings:
    episode: int
    t: int
    values: np.ndarray  # float64, one per cell-minute of the flight, in its order

    def to_body(self) -> bytes:
        return pack_body({"episode": self.episode, "t": self.t,
                      "values": np.ascontiguousarray(self.values, dtype="<f8").tobytes()})

    @classmethod
    def from_body(cls, body: bytes) -> Readings:
        w = "readings"
        obj = _unpack(body, w)
        _raise_if_refused(obj)
        return cls(int_field(obj, "episode", w), int_field(obj, "t", w), array_field(obj, "values", w, "<f8"))


@dataclass(frozen=True)
class Rejoin:
    """A drone back mid-episode (a new lifetime, or after a cut) that the swarm took back from
    period t asks the world what a real drone would know by itself: the episode it is in and
    the station it stands at."""

    episode: int
    t: int

    def to_body(self) -> bytes:
        return pack_body({"rejoin": 1, "episode": self.episode, "t": self.t})

    @classmethod
    def from_body(cls, body: bytes) -> Rejoin:
        w = "rejoin"
        obj = _unpack(body, w)
        return cls(int_field(obj, "episode", w), int_field(obj, "t", w, 0, 10_000))


def sense_request(body: bytes) -> Flight | Rejoin:
    """What a query on world/sense/<drone> asks: a flight, or a rejoin."""
    obj = _unpack(body, "sense-request")
    return Rejoin.from_body(body) if obj.get("rejoin") == 1 else Flight.from_body(body)


@dataclass(frozen=True, eq=False)
class Whereabouts:
    episode: int
    t: int
    station: int
    start: EpisodeStart

    def to_body(self) -> bytes:
        return pack_body({"episode": self.episode, "t": self.t, "station": self.station,
                          "start": self.start.to_body()})

    @classmethod
    def from_body(cls, body: bytes) -> Whereabouts:
        w = "whereabouts"
        obj = _unpack(body, w)
        _raise_if_refused(obj)
        start = obj.get("start")
        if not isinstance(start, bytes):
            raise EnvelopeRejected("bad-body", f"{w}.start is not bytes")
        return cls(int_field(obj, "episode", w), int_field(obj, "t", w), int_field(obj, "station", w),
                   EpisodeStart.from_body(start))


def refusal_body(episode: int, t: int, reason: str) -> bytes:
    """The world's reply to a flight it does not accept (`Readings.from_body` raises it as
    `EnvelopeRejected("world-refused", reason)`)."""
    return pack_body({"episode": episode, "t": t, "reason": reason[:200]})


@dataclass(frozen=True)
class WorldCommand:
    cmd: str  # "episode" or "stop"
    episode: int = 0
    seed: int = 0

    def to_body(self) -> bytes:
        return pack_body({"cmd": self.cmd, "episode": self.episode, "seed": self.seed})

    @classmethod
    def from_body(cls, body: bytes) -> WorldCommand:
        w = "world-command"
        obj = _unpack(body, w)
        cmd = obj.get("cmd")
        if cmd == "stop":
            return cls("stop")
        if cmd != "episode":
            raise EnvelopeRejected("bad-body", f"{w}.cmd={cmd!r:.20}")
        return cls("episode", int_field(obj, "episode", w), int_field(obj, "seed", w, 0, 2**32 - 1))
