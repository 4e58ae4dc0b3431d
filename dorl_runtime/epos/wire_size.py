"""Encoded sizes of EPOS messages, computed from counts rather than by encoding.

`wire.encode` picks the smallest exact vector kind and msgpack packs every field at its
smallest width, so a message's length is a function of a few numbers: the header integers, and
per vector its dimension, non-zero count, largest index gap, value range, whether every value is
an integer and whether every value is one. The fast path reports the bytes its 2·(U − 1)
messages a iteration would take; encoding them all just to take `len()` was most of its time
on I-EPOS dataset files. `vector_sizes` gets those numbers for many vectors in a few array
passes; tests/test_epos_fast.py proves the sizes equal `len(wire.encode(...))` on random
messages of every vector kind, width and header magnitude.

Everything here mirrors `wire.py` (the format) and msgpack's packer (its widths); a change to
either must change this too, and the equality test fails until it does.
"""

from __future__ import annotations

import numpy as np

_FLOAT = 9  # msgpack packs a Python float as float64: marker + 8 bytes
_MAX_INTEGRAL = 2.0**53


def int_size(v: int) -> int:
    """msgpack's packed size of an integer (fixint, then 8/16/32/64-bit, signed or unsigned)."""
    if v >= 0:
        return 1 if v < 1 << 7 else 2 if v < 1 << 8 else 3 if v < 1 << 16 else 5 if v < 1 << 32 else 9
    return 1 if v >= -(1 << 5) else 2 if v >= -(1 << 7) else 3 if v >= -(1 << 15) else 5 if v >= -(1 << 31) else 9


def _uint_sizes(v: np.ndarray) -> np.ndarray:
    """`int_size` of every element of a non-negative integer array (sums of threshold tests:
    a fifth of `np.select`'s cost on the few numbers an iteration sizes)."""
    return 1 + (v >= 1 << 7) + (v >= 1 << 8) + 2 * (v >= 1 << 16) + 4 * (v >= 1 << 32)


def _bin_sizes(n: np.ndarray) -> np.ndarray:
    """Packed size of byte strings of length n (bin 8/16/32)."""
    return n + 2 + (n >= 1 << 8) + 2 * (n >= 1 << 16)


def vector_sizes(rows: np.ndarray) -> np.ndarray:
    """Packed size of `wire.encode_vector(row)` for every row of a (R, D) array, as int64 (R,).

    One pass finds the non-zeros (of the flattened mask: `nonzero` of a 2-D float array costs
    ten times more); everything after works on the few non-zero values alone.
    """
    rows = np.asarray(rows, dtype=np.float64)
    count, dim = rows.shape
    head = 2 + int_size(dim)  # [kind, dim, ...]: array marker, kind (a fixint), dim
    flat = (rows != 0).ravel().nonzero()[0]
    out = np.full(count, head, dtype=np.int64)  # KIND_ZERO
    if flat.size == 0:
        return out
    r = flat // dim
    c = flat - r * dim
    k_all = np.bincount(r, minlength=count)
    some = k_all.nonzero()[0]
    k = k_all[some]
    starts = np.zeros(some.size, dtype=np.int64)
    np.cumsum(k[:-1], out=starts[1:])
    gaps = np.empty_like(c)
    gaps[0] = c[0]
    np.subtract(c[1:], c[:-1], out=gaps[1:])
    gaps[starts] = c[starts]  # a vector's first gap is its first index
    max_gap = np.maximum.reduceat(gaps, starts)
    vals = rows.ravel()[flat]
    integral = np.logical_and.reduceat((np.abs(vals) < _MAX_INTEGRAL) & (vals == np.round(vals)), starts)
    with np.errstate(invalid="ignore"):  # non-finite values only make a row non-integral
        lo, hi = np.minimum.reduceat(vals, starts), np.maximum.reduceat(vals, starts)
    if some.size <= _SCALAR_ROWS:  # a few rows: the formulas below on Python numbers, row by row
        for row, args in zip(some.tolist(), zip(k.tolist(), max_gap.tolist(), lo.tolist(), hi.tolist(),
                                                 integral.tolist())):
            out[row] = _size_from_counts(head, dim, *args)
        return out
    gw = 1 + (max_gap >= 1 << 8) + 2 * (max_gap >= 1 << 16)
    ones = (lo == 1.0) & (hi == 1.0)
    # integer kinds: the narrowest signed width that holds every value (v fits w bytes when
    # max(−v − 1, v) < 2^(8w − 1)), dense unless sparse is smaller
    m = np.maximum(-lo - 1.0, hi)
    width = 1 + (m >= 2.0**7) + 2 * (m >= 2.0**15) + 4 * (m >= 2.0**31)
    dense_int = head + 1 + _bin_sizes(width * dim)
    value_bytes = np.where(ones, 0, width * k)
    sparse_int = head + _uint_sizes(k) + 2 + _bin_sizes(gw * k) + _bin_sizes(value_bytes)
    int_size_ = np.where(width * dim <= k * gw + value_bytes, dense_int, sparse_int)
    sparse_f64 = head + _uint_sizes(k) + 1 + _bin_sizes(gw * k) + _bin_sizes(8 * k)
    dense_f64 = head + int(_bin_sizes(np.int64(8 * dim)))
    f64_size = np.where(k * (gw + 8) < 8 * dim, sparse_f64, dense_f64)
    out[some] = np.where(integral, int_size_, f64_size)
    return out


# up to this many non-zero rows, `vector_sizes` finishes in plain Python: an iteration of a settled
# tree changes a few responses, and the array formulas are several dozen numpy calls whatever the count
_SCALAR_ROWS = 12


def _size_from_counts(head: int, dim: int, k: int, max_gap: int, lo: float, hi: float, integral: bool) -> int:
    """`vector_sizes`'s formulas for one row with k > 0 non-zeros (the same, term for term)."""
    gw = 1 + (max_gap >= 1 << 8) + 2 * (max_gap >= 1 << 16)
    if integral:
        m = max(-lo - 1.0, hi)
        width = 1 + (m >= 2.0**7) + 2 * (m >= 2.0**15) + 4 * (m >= 2.0**31)
        value_bytes = 0 if lo == 1.0 and hi == 1.0 else width * k
        if width * dim <= k * gw + value_bytes:
            return head + 1 + _bin_size(width * dim)
        return head + int_size(k) + 2 + _bin_size(gw * k) + _bin_size(value_bytes)
    if k * (gw + 8) < 8 * dim:
        return head + int_size(k) + 1 + _bin_size(gw * k) + _bin_size(8 * k)
    return head + _bin_size(8 * dim)


def _bin_size(n: int) -> int:
    return n + 2 + (n >= 1 << 8) + 2 * (n >= 1 << 16)


def up_size(run: int, epoch: int, iteration: int, sender: int, subtree_size: int, vector_size: int) -> int:
    """`len(wire.encode(Up(...)))` from its fields and its vector's packed size."""
    # array marker, version, type, the four header integers, subtree size, dsum, dsq, vector
    return (3 + int_size(run) + int_size(epoch) + int_size(iteration) + int_size(sender) + int_size(subtree_size)
            + 2 * _FLOAT + int(vector_size))


def down_size(run: int, epoch: int, iteration: int, sender: int, agents: int, vector_size: int) -> int:
    """`len(wire.encode(Down(...)))` (the flags, 0–3, always take one byte)."""
    return (4 + int_size(run) + int_size(epoch) + int_size(iteration) + int_size(sender) + int_size(agents)
            + 2 * _FLOAT + int(vector_size))
