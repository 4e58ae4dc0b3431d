"""The fields of a msgpack message body, read with checks: one definition for every protocol that
carries maps inside an envelope (`world_protocol`, `learning_protocol`).

Each reader raises `EnvelopeRejected("bad-body", "<message>.<field>=…")` for anything that is not
what the field must be, so a receiver counts the message and carries on.
"""

from __future__ import annotations

import msgpack
import numpy as np

from dorl_runtime.agent.envelope import EnvelopeRejected


def unpack_body(body: bytes, what: str, max_bin: int = 64 << 20, max_str: int = 1 << 20,
                max_array: int = 1 << 20, max_map: int = 1 << 10) -> dict:
    """A msgpack map, or a refusal; the limits bound what a hostile body can make us allocate."""
    try:
        obj = msgpack.unpackb(body, raw=False, strict_map_key=False, max_bin_len=max_bin,
                              max_str_len=max_str, max_array_len=max_array, max_map_len=max_map)
    except Exception as err:  # garbage raises many msgpack error types; all mean "not a message"
        raise EnvelopeRejected("bad-body", f"{what}: {type(err).__name__}") from None
    if not isinstance(obj, dict):
        raise EnvelopeRejected("bad-body", f"{what}: not a map")
    return obj


def pack_body(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def int_field(obj: dict, name: str, what: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    v = obj.get(name)
    if type(v) is not int or not lo <= v <= hi:
        raise EnvelopeRejected("bad-body", f"{what}.{name}={v!r:.30}")
    return v


def float_field(obj: dict, name: str, what: str) -> float:
    v = obj.get(name)
    if type(v) not in (int, float) or not np.isfinite(v):
        raise EnvelopeRejected("bad-body", f"{what}.{name}={v!r:.30}")
    return float(v)


def array_field(obj: dict, name: str, what: str, dtype: str, count: int | None = None) -> np.ndarray:
    """Raw little-endian bytes of a fixed dtype as an array (read-only, no copy); floats finite."""
    raw = obj.get(name)
    size = np.dtype(dtype).itemsize
    if not isinstance(raw, bytes) or len(raw) % size:
        raise EnvelopeRejected("bad-body", f"{what}.{name}: not {dtype} bytes")
    arr = np.frombuffer(raw, dtype=dtype)
    if count is not None and arr.size != count:
        raise EnvelopeRejected("bad-body", f"{what}.{name}: {arr.size} values, expected {count}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise EnvelopeRejected("bad-body", f"{what}.{name}: NaN or infinite values")
    return arr


def ints_field(obj: dict, name: str, what: str, limit: int = 4096) -> tuple[int, ...]:
    v = obj.get(name)
    if not isinstance(v, list) or len(v) > limit or not all(type(x) is int and x >= 0 for x in v):
        raise EnvelopeRejected("bad-body", f"{what}.{name}: not a list of non-negative integers")
    return tuple(v)
