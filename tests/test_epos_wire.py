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


# --- the encoder's shortcuts against the plain rule; the receivers' and senders' memories -------


def _reference_encode_vector(v: np.ndarray) -> list:
    """The format's rule, spelled out value by value: the smallest exact kind (ties to dense)."""
    v = np.asarray(v, dtype=np.float64).ravel()
    dim = v.size
    nz = [i for i in range(dim) if v[i] != 0]
    if not nz:
        return [wire.KIND_ZERO, dim]
    vals = [float(v[i]) for i in nz]
    gaps = [nz[0]] + [b - a for a, b in zip(nz, nz[1:])]
    gw = 1 if max(gaps) < 256 else 2 if max(gaps) < 65536 else 4
    gap_bytes = np.array(gaps, dtype={1: "<u1", 2: "<u2", 4: "<u4"}[gw]).tobytes()
    if all(abs(x) < 2.0**53 and x == int(x) for x in vals):
        ints = [int(x) for x in vals]
        width = next(w for w in (1, 2, 4, 8) if -(1 << (8 * w - 1)) <= min(ints) and max(ints) < 1 << (8 * w - 1))
        dtype = {1: "<i1", 2: "<i2", 4: "<i4", 8: "<i8"}[width]
        ones = all(x == 1 for x in ints)
        if width * dim <= len(nz) * (gw + (0 if ones else width)):
            return [wire.KIND_DENSE_INT, dim, width, np.array([int(x) for x in v], dtype=dtype).tobytes()]
        return [wire.KIND_SPARSE_INT, dim, len(nz), gw, 0 if ones else width, gap_bytes,
                b"" if ones else np.array(ints, dtype=dtype).tobytes()]
    if len(nz) * (gw + 8) < 8 * dim:
        return [wire.KIND_SPARSE_F64, dim, len(nz), gw, gap_bytes, np.array(vals, dtype="<f8").tobytes()]
    return [wire.KIND_DENSE_F64, dim, v.astype("<f8").tobytes()]


def _random_vectors(n: int = 300):
    rng = np.random.default_rng(11)
    for i in range(n):
        dim = int(rng.choice([1, 7, 300, 1920, 70_000]))
        v = np.zeros(dim)
        k = int(rng.integers(0, dim + 1)) if rng.random() < 0.3 else int(rng.integers(0, max(1, dim // 8)))
        at = rng.choice(dim, size=min(k, dim), replace=False)
        kind = i % 7
        if kind == 0:
            v[at] = 1.0
        elif kind == 1:  # integers of every width, signed
            v[at] = rng.integers(-(2 ** int(rng.choice([3, 10, 20, 40]))), 2 ** int(rng.choice([3, 10, 20, 40])), at.size)
        elif kind == 2:
            v[at] = rng.normal(size=at.size) * 10.0 ** rng.integers(-3, 4)
        elif kind == 3:  # at and beyond 2^53: not sent as integers
            v[at] = rng.choice([2.0**53, -(2.0**53), 2.0**53 - 1, 1e300, 3.0], at.size)
        elif kind == 4:  # non-finite values still encode (decode refuses them)
            v[at] = rng.choice([np.nan, np.inf, -np.inf, 2.0], at.size)
        elif kind == 5:  # −0.0 counts as zero
            v[at] = rng.choice([-0.0, 0.0, 1.0, 2.0], at.size)
        else:  # ones and minus ones: not "all ones"
            v[at] = rng.choice([-1.0, 1.0], at.size)
        yield v


def test_encoding_is_the_formats_smallest_exact_kind_on_random_vectors():
    for v in _random_vectors():
        got, want = wire.encode_vector(v), _reference_encode_vector(v)
        assert got == want, (v.size, got[:5], want[:5])
        if np.all(np.isfinite(v)):
            assert np.array_equal(wire.decode_vector(got), v)


def test_a_decoder_decodes_as_decode_and_returns_known_vectors_without_decoding_them_again():
    # GIVEN one receiver's decoder
    dec = wire.Decoder()
    for name, msg in MESSAGES.items():
        data = wire.encode(msg)
        # WHEN the same bytes arrive twice
        first, again = dec.decode(data), dec.decode(data)
        # THEN both are decode's message, and the second shares the first's (read-only) vector
        assert messages_equal(first, wire.decode(data)) and messages_equal(again, first)
        assert again.response is first.response and not again.response.flags.writeable
    assert dec.hits == 2 * len(MESSAGES) - len(VECTORS)  # an Up and two Downs carry each vector


def test_a_decoder_remembers_a_bounded_number_of_vectors_and_bytes():
    dec = wire.Decoder(entries=4, max_bytes=64 << 10)
    for i in range(10):
        v = np.zeros(1920)
        v[i] = 1.0
        dec.decode(wire.encode(Up(0, 0, 0, 1, 1, v, 0.0, 0.0)))
    assert len(dec._known) == 4  # the newest four
    dense = wire.encode(Up(0, 0, 0, 1, 1, np.arange(1.0, 9000.0), 0.0, 0.0))  # 72 KB of float64, twice that held
    dec.decode(dense)
    assert dec._bytes <= 64 << 10 and len(dec._known) == 4


@pytest.mark.parametrize(
    "field, value", [(0, True), (0, 2.0), (1, 1920.0), (2, True), (4, 0.0)],
    ids=["kind-bool", "kind-float", "dim-float", "nnz-bool", "width-float"])
def test_a_decoder_refuses_fields_of_the_wrong_type_even_when_equal_to_a_known_vector(field, value):
    # GIVEN a decoder that knows a vector (True == 1 and 2.0 == 2 in Python)
    dec = wire.Decoder()
    good = _good()
    dec.decode(_pack(good))
    # WHEN the same vector arrives with one field of another type
    vec = list(good[9])
    vec[field] = value
    # THEN it is refused as decode refuses it
    with pytest.raises(wire.WireError, match="must be an integer"):
        dec.decode(_pack(good[:9] + [vec]))


@pytest.mark.parametrize(
    "data", [b"", _pack([1, 1, 0]), _pack(_good()[:9] + [[wire.KIND_SPARSE_INT, 10, 2, 1, 0, b"\x05\x00", b""]]),
             _pack(_good()[:9] + [[wire.KIND_DENSE_F64, 1, np.array([np.nan]).tobytes()]]),
             _pack(_good()[:9] + [[wire.KIND_SPARSE_INT, [1], 2, 1, 0, b"", b""]])])
def test_a_decoder_refuses_what_decode_refuses(data):
    dec = wire.Decoder()
    for _ in range(2):  # a refused vector is not remembered
        with pytest.raises(wire.WireError):
            dec.decode(data)
    assert dec.hits == 0


def test_an_encoder_reuses_a_slots_last_encoding_only_for_the_same_bits():
    enc = wire.Encoder()
    v = VECTORS["sparse-counts"].copy()
    first = enc.vector("up", v)
    assert enc.vector("up", v.copy()) is first and enc.hits == 1
    assert enc.vector("down", v) == first and enc.hits == 1  # another slot: encoded again
    v[7] += 1.0  # changed in place after it was sent
    assert enc.vector("up", v) == wire.encode_vector(v) != first
    z = np.zeros(5)
    negative_zero = -z
    assert enc.vector("z", z) == enc.vector("z", negative_zero) == wire.encode_vector(negative_zero)
    nan = np.array([np.nan, 1.0])
    assert enc.vector("n", nan) == wire.encode_vector(nan) and enc.vector("n", nan) == wire.encode_vector(nan)
    enc.forget()
    assert enc.vector("up", v) == wire.encode_vector(v)
