"""Wire format: every message type round-trips, the bytes are pinned, garbage is refused."""

import msgpack
import numpy as np
import pytest

from dorl_runtime.epos import wire
from dorl_runtime.epos.messages import Down, Up, messages_equal


def _vectors():
    rng = np.random.default_rng(0)
    counts = np.zeros(1920)
    counts[rng.choice(1920, 400, replace=False)] = rng.integers(1, 4, 400)
    ones = np.zeros(1920)
    ones[rng.choice(1920, 30, replace=False)] = 1.0
    sparse_real = np.zeros(500)
    sparse_real[[3, 300]] = [0.25, -7.5]
    return {
        "zero": np.zeros(12),
        "dense-int": rng.integers(-3, 4, 50).astype(float),
        "sparse-ones": ones,
        "sparse-counts": counts,
        "dense-float": rng.normal(size=40),
        "sparse-float": sparse_real,
        "big-int": np.array([0.0, 2.0**40, -(2.0**35), 1.0]),
    }


VECTORS = _vectors()


def _messages():
    for name, v in VECTORS.items():
        yield f"up-{name}", Up(run=3, epoch=2, iteration=17, sender=5, subtree_size=9, response=v, dsum=1.5, dsq=0.75)
        for approved, final in ((True, False), (False, True)):
            yield (f"down-{name}-{approved}-{final}",
                   Down(run=3, epoch=2, iteration=17, sender=1, agents=64, approved=approved, final=final,
                        response=v, dsum=-2.0, dsq=4.0))


MESSAGES = dict(_messages())


@pytest.mark.parametrize("name", list(MESSAGES))
def test_round_trip(name):
    msg = MESSAGES[name]
    back = wire.decode(wire.encode(msg))
    assert messages_equal(msg, back)
    assert back.response.dtype == np.float64 and not back.response.flags.writeable


def test_golden_bytes():
    v = np.zeros(16)
    v[[1, 4, 9]] = [1, 2, 1]
    up = Up(7, 1, 3, 12, 5, v, 1.5, 2.25)
    down = Down(7, 1, 3, 2, 15, True, False, np.array([0.5, -1.25, 0.0, 2.0]), 4.0, 6.5)
    assert wire.encode(up).hex() == (
        "9a01010701030c05cb3ff8000000000000cb4002000000000000970210030101c403010305c403010201")
    assert wire.encode(down).hex() == (
        "9b0102070103020f01cb4010000000000000cb401a0000000000009604040301c403000102c418"
        "000000000000e03f000000000000f4bf0000000000000040")


def test_drone_responses_are_compact():
    leaf = wire.encode(Up(0, 0, 0, 1, 1, VECTORS["sparse-ones"], 0.3, 0.09))
    root = wire.encode(Up(0, 0, 0, 1, 16, VECTORS["sparse-counts"], 4.0, 1.2))
    assert len(leaf) < 100  # 30 ones: one gap byte each, no values
    assert len(root) < 1000  # 400 counts of 1-3 among 1 920 cells, vs 15 KB of float64
    assert wire.encode_vector(VECTORS["sparse-ones"])[0] == wire.KIND_SPARSE_INT


def test_integer_vectors_are_sent_as_integers_and_real_ones_exactly():
    assert wire.encode_vector(VECTORS["dense-int"])[0] == wire.KIND_DENSE_INT
    assert wire.encode_vector(VECTORS["dense-float"])[0] == wire.KIND_DENSE_F64
    assert wire.encode_vector(VECTORS["sparse-float"])[0] == wire.KIND_SPARSE_F64
    assert wire.encode_vector(VECTORS["zero"]) == [wire.KIND_ZERO, 12]


def _good():
    return msgpack.unpackb(wire.encode(MESSAGES["up-sparse-ones"]), raw=False)


def _pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"", "not a msgpack message"),
        (b"\xc1garbage", "not a msgpack message"),
        (_pack({"a": 1}), "not a msgpack message|must be a list"),
        (_pack([1, 1, 0]), "must be a list"),
        (_pack([2] + _good()[1:]), "schema version 2"),
        (_pack(_good()[:1] + [9] + _good()[2:]), "unknown message type 9"),
        (_pack(_good()[:6] + _good()[7:]), "expected 4"),
        (_pack(_good()[:2] + ["x"] + _good()[3:]), "run must be an integer"),
        (_pack(_good()[:6] + [0] + _good()[7:]), "subtree size"),
        (_pack(_good()[:7] + ["1.5"] + _good()[8:]), "dsum must be a number"),
        (_pack(_good()[:9] + [[wire.KIND_SPARSE_INT, 1920, 30, 1, 0, b"\x01", b""]]), "gaps has 1 bytes"),
        (_pack(_good()[:9] + [[wire.KIND_SPARSE_INT, 10, 2, 1, 0, b"\x05\x00", b""]]), "strictly increasing"),
        (_pack(_good()[:9] + [[wire.KIND_SPARSE_INT, 10, 2, 1, 0, b"\x05\x09", b""]]), "outside the vector"),
        (_pack(_good()[:9] + [[wire.KIND_DENSE_INT, 4, 3, b"\x00" * 12]]), "int width 3"),
        (_pack(_good()[:9] + [[wire.KIND_DENSE_F64, 1, b"\x00" * 7]]), "dense values has 7 bytes"),
        (_pack(_good()[:9] + [[wire.KIND_DENSE_F64, 1, np.array([np.nan]).tobytes()]]), "non-finite"),
        (_pack(_good()[:9] + [[7, 4]]), "vector kind"),
        (_pack(_good()[:9] + [[0, 0]]), "vector dim"),
        (wire.encode(MESSAGES["up-zero"]) + b"\x00", "not a msgpack message"),
    ],
)
def test_garbage_is_refused_with_a_clear_error(data, match):
    with pytest.raises(wire.WireError, match=match):
        wire.decode(data)


def test_only_messages_encode():
    with pytest.raises(TypeError):
        wire.encode("hello")
