"""The agents' tie-breaking generator: java.util.Random's 48-bit LCG, reproduced bit for bit.

I-EPOS breaks ties with each agent's `java.util.Random`, seeded from one master
`Random(seed).nextLong()` per agent in index order. Using the same generator (the algorithm is
specified in the Java API documentation) lets a run with the same seed break ties exactly as the
reference does, so selections can be compared plan for plan, and it gives every agent a seed it
can compute alone from (master seed, its id) — no shared state, as the Zenoh runtime needs.
"""

from __future__ import annotations

import numpy as np

_MULT = 0x5DEECE66D
_ADD = 0xB
_MASK = (1 << 48) - 1
_DOUBLE_UNIT = 1.0 / (1 << 53)
_CHUNK = 128  # draws per vectorised batch; ties rarely need more
_SCALAR_DRAWS = 8  # up to this many draws, plain integer arithmetic beats the array version
_U_MASK, _U21, _U22, _U27 = np.uint64(_MASK), np.uint64(21), np.uint64(22), np.uint64(27)


def _affine_power(steps: int) -> tuple[int, int]:
    """(a, c) with state_after_steps = (a·state + c) mod 2^48, by repeated squaring."""
    a, c = 1, 0
    base_a, base_c = _MULT, _ADD
    while steps:
        if steps & 1:
            a, c = (a * base_a) & _MASK, (c * base_a + base_c) & _MASK
        base_a, base_c = (base_a * base_a) & _MASK, (base_c * base_a + base_c) & _MASK
        steps >>= 1
    return a, c


def _jump_tables(n: int) -> tuple[np.ndarray, np.ndarray]:
    mult = np.empty(n, dtype=np.uint64)
    add = np.empty(n, dtype=np.uint64)
    a, c = 1, 0
    for k in range(n):
        a, c = (a * _MULT) & _MASK, (c * _MULT + _ADD) & _MASK
        mult[k], add[k] = a, c
    return mult, add


_JUMP_MULT, _JUMP_ADD = _jump_tables(2 * _CHUNK)


def _tables(steps: int) -> tuple[np.ndarray, np.ndarray]:
    global _JUMP_MULT, _JUMP_ADD
    if steps > _JUMP_MULT.size:
        _JUMP_MULT, _JUMP_ADD = _jump_tables(max(steps, 2 * _JUMP_MULT.size))
    return _JUMP_MULT, _JUMP_ADD


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def next_double_from(state: int) -> tuple[int, float]:
    """(new state, `nextDouble()`) of a raw 48-bit LCG state, for scans in plain Python."""
    state = (state * _MULT + _ADD) & _MASK
    hi = state >> 22
    state = (state * _MULT + _ADD) & _MASK
    return state, ((hi << 27) + (state >> 21)) * _DOUBLE_UNIT


class JavaRandom:
    """`java.util.Random` with the calls EPOS needs; `random(n)` draws n doubles at once."""

    __slots__ = ("_state",)

    def __init__(self, seed: int) -> None:
        self._state = (int(seed) ^ _MULT) & _MASK

    def _next(self, bits: int) -> int:
        self._state = (self._state * _MULT + _ADD) & _MASK
        return _signed(self._state >> (48 - bits), 32)

    def next_long(self) -> int:
        hi = self._next(32)
        lo = self._next(32)
        return _signed(((hi << 32) + lo) & ((1 << 64) - 1), 64)

    def next_double(self) -> float:
        return ((self._next(26) << 27) + self._next(27)) * _DOUBLE_UNIT

    def random(self, n: int) -> np.ndarray:
        """n successive `nextDouble()` values, identical to n scalar calls."""
        if n <= _SCALAR_DRAWS:  # the few draws of a tie-break: scalar calls cost a tenth
            return np.array([self.next_double() for _ in range(n)], dtype=np.float64)
        out = np.empty(n, dtype=np.float64)
        done = 0
        while done < n:
            m = min(n - done, _CHUNK)
            # state after k steps is (a_k·s + c_k) mod 2^48; uint64 products wrap mod 2^64, a
            # multiple of 2^48, so masking gives the exact LCG state.
            states = (_JUMP_MULT[: 2 * m] * np.uint64(self._state) + _JUMP_ADD[: 2 * m]) & np.uint64(_MASK)
            hi = states[0::2] >> np.uint64(22)
            lo = states[1::2] >> np.uint64(21)
            out[done : done + m] = ((hi << np.uint64(27)) + lo).astype(np.float64) * _DOUBLE_UNIT
            self._state = int(states[-1])
            done += m
        return out

    def jump(self, steps: int) -> None:
        a, c = _affine_power(steps)
        self._state = (a * self._state + c) & _MASK


class JavaRandomBank:
    """Many agents' `JavaRandom` streams in one array, for drawing across agents at once."""

    __slots__ = ("state",)

    def __init__(self, seeds) -> None:
        self.state = np.array([(int(s) ^ _MULT) & _MASK for s in seeds], dtype=np.uint64)

    def draws(self, rows: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """(len(rows), max(counts)) doubles: row r holds the next counts[r] `nextDouble()`s of
        agent rows[r] (the rest of the row is filler); each agent advances by its own count."""
        steps = 2 * int(counts.max())
        mult, add = _tables(steps)
        states = np.multiply(self.state[rows, None], mult[:steps])
        states += add[:steps]
        states &= _U_MASK
        self.state[rows] = states[np.arange(rows.size), 2 * counts - 1]
        hi = states[:, 0::2] >> _U22
        hi <<= _U27
        hi += states[:, 1::2] >> _U21
        return hi.astype(np.float64) * _DOUBLE_UNIT


def agent_seed(master_seed: int, agent_index: int) -> int:
    """The seed I-EPOS gives the agent created `agent_index`-th: Random(master).nextLong() #index."""
    if agent_index < 0:
        raise ValueError(f"agent_index must be >= 0, got {agent_index}")
    r = JavaRandom(master_seed)
    r.jump(2 * agent_index)  # each nextLong() advances the LCG twice
    return r.next_long()


def agent_rng(master_seed: int, agent_index: int) -> JavaRandom:
    return JavaRandom(agent_seed(master_seed, agent_index))
