"""Bytes on the wire for EPOS messages: msgpack, a schema version, explicit integer type codes.

    message = [VERSION, TYPE, run, epoch, iteration, sender, *fields]
      TYPE_UP   (1): subtree_size, dsum, dsq, vector
      TYPE_DOWN (2): agents, flags (1 approved | 2 final), dsum, dsq, vector
    vector  = [KIND, dim, *payload], the smallest exact encoding of the response:
      ZERO        (0): nothing
      DENSE_INT   (1): width, little-endian signed ints of `width` bytes
      SPARSE_INT  (2): nnz, gap_width, value_width, gaps, values   (value_width 0: all ones)
      DENSE_F64   (3): little-endian float64s
      SPARSE_F64  (4): nnz, gap_width, gaps, float64 values

Gaps are the first non-zero index, then the differences between successive ones, so a drone's
subtree response — a few hundred small counts among 1 920 cells — costs about two bytes per
non-zero cell instead of 15 KB of float64. Integer kinds are used only where every value is an
integer below 2^53, so decoding gives back the exact float64 vector.

`decode` trusts nothing: every field's type, range and length is checked and any failure raises
`WireError` naming what was wrong. Nothing is unpickled.

An agent process sends and receives a few messages per iteration, so their per-message cost is
its CPU time: `Decoder` (one per receiver) hands back the array it decoded for a byte-identical
vector encoding, and `Encoder` (one per sender) the encoding it made for a bit-identical vector
on the same slot; both change no byte and no value (tests/test_agent_units.py runs swarms with
and without them).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from dorl_runtime.epos.messages import Down, Message, Up

VERSION = 1
TYPE_UP = 1
TYPE_DOWN = 2
KIND_ZERO, KIND_DENSE_INT, KIND_SPARSE_INT, KIND_DENSE_F64, KIND_SPARSE_F64 = range(5)
MAX_DIM = 1 << 24
_INT_DTYPES = {1: "<i1", 2: "<i2", 4: "<i4", 8: "<i8"}
_GAP_DTYPES = {1: "<u1", 2: "<u2", 4: "<u4"}
_FLAG_APPROVED, _FLAG_FINAL = 1, 2


class WireError(ValueError):
    """Bytes that are not a valid EPOS message of this schema (a peer's fault, not ours)."""


# --- encoding -----------------------------------------------------------------------------------


def _int_width(lo: int, hi: int) -> int:
    for w in (1, 2, 4, 8):
        bound = 1 << (8 * w - 1)
        if -bound <= lo and hi < bound:
            return w
    raise ValueError("integer out of range")  # unreachable below 2^53


def _gap_width(max_gap: int) -> int:
    return 1 if max_gap < 1 << 8 else 2 if max_gap < 1 << 16 else 4


def encode_vector(v: np.ndarray) -> list:
    v = np.asarray(v, dtype=np.float64)
    dim = int(v.size)
    nz = np.flatnonzero(v)
    n = int(nz.size)
    if n == 0:
        return [KIND_ZERO, dim]
    vals = v.ravel()[nz]
    gaps = nz.copy()  # the first index, then the differences between successive ones
    np.subtract(nz[1:], nz[:-1], out=gaps[1:])
    gw = _gap_width(int(gaps.max()))
    # Every step below is one array call on the few non-zeros: this runs on every message an
    # agent sends, so each numpy call (about 1 µs) counts. min/max also rule out NaN and ±inf
    # (comparisons with NaN are false), and make the cast to int64 exact and warning-free.
    lo, hi = float(vals.min()), float(vals.max())
    if -2.0**53 < lo and hi < 2.0**53:
        ivals = vals.astype(np.int64)
        integral = bool((ivals == vals).all())
    else:
        integral = False
    if integral:
        width = _int_width(int(lo), int(hi))
        ones = lo == hi == 1.0
        if width * dim <= n * (gw + (0 if ones else width)):
            return [KIND_DENSE_INT, dim, width, v.astype(np.int64).astype(_INT_DTYPES[width]).tobytes()]
        return [KIND_SPARSE_INT, dim, n, gw, 0 if ones else width,
                gaps.astype(_GAP_DTYPES[gw]).tobytes(),
                b"" if ones else ivals.astype(_INT_DTYPES[width]).tobytes()]
    if n * (gw + 8) < 8 * dim:
        return [KIND_SPARSE_F64, dim, n, gw, gaps.astype(_GAP_DTYPES[gw]).tobytes(),
                vals.astype("<f8").tobytes()]
    return [KIND_DENSE_F64, dim, v.astype("<f8").tobytes()]


def encode(msg: Message, *, vector: list | None = None) -> bytes:
    """Bytes of one message; pass `vector=encode_vector(...)` to reuse an encoded response."""
    if not isinstance(msg, (Up, Down)):
        raise TypeError(f"not an EPOS message: {type(msg).__name__}")
    vec = encode_vector(msg.response) if vector is None else vector
    head = [VERSION, None, msg.run, msg.epoch, msg.iteration, msg.sender]
    if isinstance(msg, Up):
        head[1] = TYPE_UP
        body = [msg.subtree_size, float(msg.dsum), float(msg.dsq), vec]
    elif isinstance(msg, Down):
        head[1] = TYPE_DOWN
        flags = (_FLAG_APPROVED if msg.approved else 0) | (_FLAG_FINAL if msg.final else 0)
        body = [msg.agents, flags, float(msg.dsum), float(msg.dsq), vec]
    else:
        raise TypeError(f"not an EPOS message: {type(msg).__name__}")
    return msgpack.packb(head + body, use_bin_type=True)


# --- decoding -----------------------------------------------------------------------------------


def _int(value, what: str, lo: int = 0, hi: int = (1 << 63) - 1) -> int:
    if type(value) is not int:  # msgpack gives exact ints; bool (an int subclass) is refused too
        raise WireError(f"{what} must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError(f"{what} = {value} is outside [{lo}, {hi}]")
    return value


def _float(value, what: str) -> float:
    if type(value) is float:
        if not math.isfinite(value):
            raise WireError(f"{what} is not finite")
        return value
    if type(value) is not int:
        raise WireError(f"{what} must be a number, got {type(value).__name__}")
    return float(value)


def _bytes(value, what: str, size: int) -> bytes:
    if not isinstance(value, bytes):
        raise WireError(f"{what} must be bytes, got {type(value).__name__}")
    if len(value) != size:
        raise WireError(f"{what} has {len(value)} bytes, expected {size}")
    return value


def _indices(gaps_raw: bytes, gw: int, nnz: int, dim: int) -> np.ndarray:
    gaps = np.frombuffer(_bytes(gaps_raw, "gaps", gw * nnz), dtype=_GAP_DTYPES[gw])
    # unsigned gaps: strictly increasing is no zero gap after the first
    if nnz > 1 and np.count_nonzero(gaps[1:]) < nnz - 1:
        raise WireError("sparse indices are not strictly increasing")
    idx = gaps.astype(np.int64).cumsum()  # (cumsum(dtype=) of small ints takes a slower loop)
    if nnz and idx[-1] >= dim:
        raise WireError(f"sparse index {int(idx[-1])} is outside the vector of {dim}")
    return idx


_FIELDS = {KIND_ZERO: 2, KIND_DENSE_INT: 4, KIND_SPARSE_INT: 7, KIND_DENSE_F64: 3, KIND_SPARSE_F64: 6}


def decode_vector(obj) -> np.ndarray:
    if not isinstance(obj, list) or len(obj) < 2:
        raise WireError("vector must be a list [kind, dim, ...]")
    kind = _int(obj[0], "vector kind", 0, KIND_SPARSE_F64)
    dim = _int(obj[1], "vector dim", 1, MAX_DIM)
    expected = _FIELDS[kind]
    if len(obj) != expected:
        raise WireError(f"vector of kind {kind} has {len(obj)} fields, expected {expected}")
    out = np.zeros(dim)
    floats = False  # integer kinds cannot hold NaN or ±inf: only float kinds are checked below
    if kind == KIND_DENSE_INT:
        width = _int(obj[2], "int width", 1, 8)
        if width not in _INT_DTYPES:
            raise WireError(f"int width {width} is not 1, 2, 4 or 8")
        out[:] = np.frombuffer(_bytes(obj[3], "dense values", width * dim), dtype=_INT_DTYPES[width])
    elif kind == KIND_SPARSE_INT:
        nnz = _int(obj[2], "nnz", 0, dim)
        gw = _int(obj[3], "gap width", 1, 4)
        width = _int(obj[4], "value width", 0, 8)
        if gw not in _GAP_DTYPES or (width and width not in _INT_DTYPES):
            raise WireError(f"gap width {gw} / value width {width} not supported")
        idx = _indices(obj[5], gw, nnz, dim)
        if width == 0:
            _bytes(obj[6], "values", 0)
            out[idx] = 1.0
        else:
            vals = np.frombuffer(_bytes(obj[6], "values", width * nnz), dtype=_INT_DTYPES[width])
            out[idx] = vals.astype(np.float64)  # converted first: scattering ints into floats is slower
    elif kind == KIND_DENSE_F64:
        out[:] = np.frombuffer(_bytes(obj[2], "dense values", 8 * dim), dtype="<f8")
        floats = True
    elif kind == KIND_SPARSE_F64:
        nnz = _int(obj[2], "nnz", 0, dim)
        gw = _int(obj[3], "gap width", 1, 4)
        if gw not in _GAP_DTYPES:
            raise WireError(f"gap width {gw} not supported")
        idx = _indices(obj[4], gw, nnz, dim)
        out[idx] = np.frombuffer(_bytes(obj[5], "values", 8 * nnz), dtype="<f8")
        floats = True
    if floats and not np.isfinite(out).all():
        raise WireError("vector has non-finite values")
    out.setflags(write=False)
    return out


def decode(data: bytes) -> Message:
    return _decode(data, decode_vector)


def _decode(data, vector) -> Message:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, use_list=True, strict_map_key=True,
                              max_bin_len=8 * MAX_DIM, max_array_len=64, max_map_len=0, max_str_len=64)
    except Exception as err:  # msgpack raises several unrelated types for garbage
        raise WireError(f"not a msgpack message: {err}") from None
    if not isinstance(obj, list) or len(obj) < 6:
        raise WireError("message must be a list [version, type, run, epoch, iteration, sender, ...]")
    version = _int(obj[0], "schema version", 0, 255)
    if version != VERSION:
        raise WireError(f"schema version {version}; this build reads version {VERSION}")
    mtype = _int(obj[1], "message type", 0, 255)
    run = _int(obj[2], "run", -(1 << 63))
    epoch = _int(obj[3], "epoch")
    iteration = _int(obj[4], "iteration")
    sender = _int(obj[5], "sender", -(1 << 63))
    body = obj[6:]
    if mtype == TYPE_UP:
        if len(body) != 4:
            raise WireError(f"UP message has {len(body)} fields after the header, expected 4")
        return Up(run, epoch, iteration, sender, _int(body[0], "subtree size", 1),
                  vector(body[3]), _float(body[1], "dsum"), _float(body[2], "dsq"))
    if mtype == TYPE_DOWN:
        if len(body) != 5:
            raise WireError(f"DOWN message has {len(body)} fields after the header, expected 5")
        flags = _int(body[1], "flags", 0, _FLAG_APPROVED | _FLAG_FINAL)
        return Down(run, epoch, iteration, sender, _int(body[0], "agents", 1),
                    bool(flags & _FLAG_APPROVED), bool(flags & _FLAG_FINAL),
                    vector(body[4]), _float(body[2], "dsum"), _float(body[3], "dsq"))
    raise WireError(f"unknown message type {mtype}")


class Decoder:
    """`decode` for one receiver, remembering the vectors it decoded last.

    Once a tree settles, most responses an agent receives are the ones it received the
    iteration before, byte for byte. A vector whose encoding (every field, its bytes included)
    equals a remembered one gets the remembered array back: the same values, already checked,
    read-only, so sharing it between messages is safe. The memory is bounded in entries and in
    bytes; any other vector is decoded and checked as `decode` does.
    """

    def __init__(self, entries: int = 16, max_bytes: int = 2 << 20) -> None:
        self.entries = entries
        self.max_bytes = max_bytes
        self._known: dict[tuple, np.ndarray] = {}
        self._bytes = 0
        self.hits = 0

    def decode(self, data: bytes) -> Message:
        return _decode(data, self._vector)

    def _vector(self, obj) -> np.ndarray:
        # Only fields of exactly int or bytes are compared: equal tuples are then the same
        # encoding (True == 1 and 1.0 == 1 would otherwise match fields decode_vector refuses).
        if type(obj) is list and all(type(f) is int or type(f) is bytes for f in obj):
            key = tuple(obj)
            hit = self._known.get(key)
        else:
            key = hit = None
        if hit is not None:
            self.hits += 1
            self._known[key] = self._known.pop(key)  # the most recently used again
            return hit
        vec = decode_vector(obj)  # raises WireError on anything malformed
        size = vec.nbytes + sum(len(f) for f in obj if isinstance(f, bytes))
        if key is not None and self.entries > 0 and 2 * size <= self.max_bytes:
            known = self._known
            while len(known) >= self.entries or self._bytes + size > self.max_bytes:
                old_key = next(iter(known))  # the least recently used
                self._bytes -= known.pop(old_key).nbytes + sum(len(f) for f in old_key if isinstance(f, bytes))
            known[key] = vec
            self._bytes += size
        return vec


class Encoder:
    """`encode_vector` for one sender, remembering the last vector sent on each slot (a receiver
    and phase): a response whose bytes equal the last one's on its slot gets that one's
    encoding again. Bit-for-bit equal vectors have one encoding (−0.0 and 0.0 differ in bits
    and are simply encoded again), and the bytes are a copy, so an array changed in place after
    it was sent is not mistaken for what was sent."""

    def __init__(self) -> None:
        self._last: dict[object, tuple[tuple, bytes, list]] = {}
        self.hits = 0

    def vector(self, slot, v: np.ndarray) -> list:
        v = np.asarray(v, dtype=np.float64)
        raw = v.tobytes()  # one copy and a memcmp: cheaper than (a == b).all() on 1 920 values
        last = self._last.get(slot)
        if last is not None and last[1] == raw and last[0] == v.shape:
            self.hits += 1
            return last[2]
        enc = encode_vector(v)
        self._last[slot] = (v.shape, raw, enc)
        return enc

    def forget(self) -> None:
        self._last.clear()
