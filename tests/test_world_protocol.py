"""The drone ↔ world messages: every one survives the wire unchanged, the wire bytes stay what they
are, and anything hostile is refused as EnvelopeRejected("bad-body") naming the field."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from dorl_runtime.agent.envelope import EnvelopeRejected
from dorl_runtime.agent.world_protocol import (
    MAX_CELL_MINUTES, EpisodeStart, Flight, Readings, WorldCommand, refusal_body,
)

RNG = np.random.default_rng(0)
START = EpisodeStart(
    episode=3, seed=42, start=81, periods=8, drones=(0, 1, 2),
    history=RNG.random((3, 4, 5)) * 10, coef=RNG.standard_normal((4, 4)),
)
FLIGHT = Flight(episode=3, t=1, origin=2, dest=0, cost=0.625, ones=np.array([7, 3, 19], dtype=np.int32),
                visits=np.array([1, 0], dtype=np.int64))
READINGS = Readings(episode=3, t=1, values=np.array([2.0, 0.0, 17.0]))


def same(a, b) -> bool:
    """Field by field, arrays by value and dtype (the messages compare by identity: eq=False)."""
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (np.array_equal(x, y) and x.dtype == np.asarray(y).dtype and x.shape == y.shape):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


@pytest.mark.parametrize("msg", [START, FLIGHT, READINGS], ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg):
    back = type(msg).from_body(msg.to_body())
    assert same(back, msg)


def test_array_dtypes_on_the_wire_are_fixed():
    back = EpisodeStart.from_body(START.to_body())
    assert back.history.dtype == np.dtype("<f8") and back.coef.dtype == np.dtype("<f8")
    f = Flight.from_body(Flight(0, 0, 0, 0, 0.5, np.array([1, 2], dtype=np.int64),
                                np.array([3], dtype=np.int32)).to_body())
    assert f.ones.dtype == np.dtype("<i4") and f.visits.dtype == np.dtype("<i8")
    assert list(f.ones) == [1, 2] and list(f.visits) == [3]


def test_the_flight_wire_bytes_are_stable():
    # golden: a change here changes what every drone and world already deployed reads
    body = Flight(1, 2, 3, 0, 0.5, np.array([258], dtype=np.int32), np.array([1], dtype=np.int64)).to_body()
    assert body == msgpack.packb({
        "episode": 1, "t": 2, "origin": 3, "dest": 0, "cost": 0.5,
        "ones": b"\x02\x01\x00\x00", "visits": b"\x01\x00\x00\x00\x00\x00\x00\x00",
    }, use_bin_type=True)


@pytest.mark.parametrize("cmd", [WorldCommand("episode", 5, 123), WorldCommand("stop")])
def test_world_commands_round_trip(cmd):
    assert WorldCommand.from_body(cmd.to_body()) == cmd


def test_a_refusal_is_read_as_world_refused_with_its_reason():
    with pytest.raises(EnvelopeRejected) as err:
        Readings.from_body(refusal_body(3, 1, "teleport: drone 1 is at station 2, not 0"))
    assert err.value.reason == "world-refused" and err.value.detail.startswith("teleport:")


# --- hostile bodies -------------------------------------------------------------------------------


def tampered(msg, **change) -> bytes:
    obj = msgpack.unpackb(msg.to_body(), raw=False)
    for k, v in change.items():
        if v is None:
            obj.pop(k)
        else:
            obj[k] = v
    return msgpack.packb(obj, use_bin_type=True)


NAN = np.array([1.0, np.nan, 2.0]).tobytes()
HOSTILE = [
    (Flight, b"\xc1 not msgpack", "flight: "),
    (Flight, msgpack.packb([1, 2, 3]), "flight: not a map"),
    (Flight, tampered(FLIGHT, t="1"), "flight.t="),
    (Flight, tampered(FLIGHT, episode=-1), "flight.episode="),
    (Flight, tampered(FLIGHT, origin=True), "flight.origin="),
    (Flight, tampered(FLIGHT, dest=None), "flight.dest="),
    (Flight, tampered(FLIGHT, cost=float("nan")), "flight.cost="),
    (Flight, tampered(FLIGHT, cost="cheap"), "flight.cost="),
    (Flight, tampered(FLIGHT, ones=b"\x01\x02\x03"), "flight.ones: not <i4 bytes"),
    (Flight, tampered(FLIGHT, ones=[1, 2]), "flight.ones: not <i4 bytes"),
    (Flight, tampered(FLIGHT, visits=b"\x00" * 12), "flight.visits: not <i8 bytes"),
    (Flight, tampered(FLIGHT, ones=b"\x00" * 4 * (MAX_CELL_MINUTES + 1)), "flight: too many"),
    (Readings, tampered(READINGS, values=NAN), "readings.values: NaN"),
    (Readings, tampered(READINGS, values=b"\x00" * 7), "readings.values: not <f8 bytes"),
    (Readings, tampered(READINGS, t=None), "readings.t="),
    (EpisodeStart, tampered(START, shape=[3, 4]), "episode-start.shape="),
    (EpisodeStart, tampered(START, shape=[3, 4, 0]), "episode-start.shape="),
    (EpisodeStart, tampered(START, shape=[65, 4, 5]), "episode-start.shape="),
    (EpisodeStart, tampered(START, shape=[3, 1 << 20, 1 << 20]), "episode-start.shape="),  # huge
    (EpisodeStart, tampered(START, shape=[3, 4, 6]), "episode-start.history: 60 values, expected 72"),
    (EpisodeStart, tampered(START, history=np.full(60, np.inf).tobytes()), "episode-start.history: NaN"),
    (EpisodeStart, tampered(START, coef=b"\x00" * 8), "episode-start.coef: 1 values, expected 16"),
    (EpisodeStart, tampered(START, periods=0), "episode-start.periods="),
    (EpisodeStart, tampered(START, drones=[0, -1]), "episode-start.drones:"),
    (EpisodeStart, tampered(START, drones="0,1"), "episode-start.drones:"),
    (WorldCommand, msgpack.packb({"cmd": "dance"}), "world-command.cmd="),
    (WorldCommand, msgpack.packb({"cmd": "episode", "episode": 1}), "world-command.seed="),
    (WorldCommand, msgpack.packb({"cmd": "episode", "episode": 1, "seed": 2**32}), "world-command.seed="),
    (WorldCommand, msgpack.packb({"cmd": "episode", "episode": 1.0, "seed": 1}), "world-command.episode="),
]


@pytest.mark.parametrize(("cls", "body", "names"), HOSTILE, ids=[h[2] for h in HOSTILE])
def test_a_hostile_body_is_refused_naming_the_field(cls, body, names):
    with pytest.raises(EnvelopeRejected) as err:
        cls.from_body(body)
    assert err.value.reason == "bad-body"
    assert err.value.detail.startswith(names), err.value.detail
