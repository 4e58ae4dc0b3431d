"""Per-drone random streams: every random number of an episode, named by who draws it and when.

A drone running as its own process must draw exactly what the in-process `World` draws for it:
its plans, its random direction (the EPOS baseline), the uniform it samples its PPO action with,
and the EPOS run seed every drone shares. So no number comes from a generator shared by the
swarm; each is a pure function of (episode seed, purpose, drone, period index), the period index
t counted from 0 within the episode. A drone restarted mid-episode gets the same numbers, and
drones that never talk still agree on the seed of each period's EPOS run.

The purpose tags are part of the streams' definition: changing one changes every episode.

`action_uniforms` gives the learner the uniforms of a whole batch of drones at once: the same
numbers as `action_uniform`, without building a Generator per drone (~50 µs each, which at 128
drones × 240 minute-steps of a MAPPO rollout cost more than the rollout's world). It writes out
numpy's SeedSequence hash and PCG64's seeding and first double, streams numpy keeps stable
across versions; tests/test_streams.py checks it against `action_uniform`.
"""

from __future__ import annotations

import numpy as np

from dorl_runtime.env.grid import N_ACTIONS

PLANS = 1  # the drone's plans of one period (search cells, destinations, energy budgets)
DIRECTION = 2  # the EPOS baseline's random direction
ACTION = 3  # the uniform a drone samples its PPO action with
EPOS = 4  # the period's EPOS run seed (no drone: the same for all)


def drone_stream(seed: int, drone: int, t: int, purpose: int) -> np.random.Generator:
    """Drone `drone`'s numbers for `purpose` in period index `t` of the episode seeded `seed`."""
    return np.random.default_rng([int(seed), int(purpose), int(drone), int(t)])


def epos_seed(seed: int, t: int) -> int:
    """The seed of period t's EPOS run, the same for every drone; fits 31 bits (Java's int)."""
    return int(np.random.SeedSequence([int(seed), EPOS, int(t)]).generate_state(1)[0] >> 1)


def random_direction(seed: int, drone: int, t: int) -> int:
    """The direction the EPOS baseline's drone `drone` flies in period t (uniform over all)."""
    return int(drone_stream(seed, drone, t, DIRECTION).integers(0, N_ACTIONS))


def action_uniform(seed: int, drone: int, t: int) -> float:
    """The uniform in [0, 1) with which drone `drone` samples its action at step t (inverse CDF,
    `policy.numpy_policy.sample_actions`)."""
    return float(drone_stream(seed, drone, t, ACTION).random())


def action_uniforms(seeds, drones: int, t: int) -> np.ndarray:
    """(len(seeds), drones): `action_uniform(seeds[e], u, t)` for every episode e and drone u."""
    entropies = [[int(seed), ACTION, u, int(t)] for seed in seeds for u in range(int(drones))]
    return _first_doubles(entropies).reshape(len(seeds), int(drones))


# -- numpy's SeedSequence → PCG64 → Generator.random(), written out for many seeds at once --------

_M32, _M64, _M128 = (1 << 32) - 1, (1 << 64) - 1, (1 << 128) - 1
_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875  # SeedSequence's entropy-mixing hash
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED  # SeedSequence.generate_state's hash
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_POOL = 4  # SeedSequence's default pool size (uint32 words)
_PCG_MULT = (2549297995355413924 << 64) + 4865540595714422341  # PCG64's 128-bit multiplier


def _uint32_words(entropy: list[int]) -> list[int]:
    """A list of non-negative ints as SeedSequence reads it: each int as its little-endian
    32-bit words (0 as one word)."""
    words: list[int] = []
    for n in entropy:
        if n < 0:
            raise ValueError(f"stream entropy must be non-negative, got {n}")
        words.append(n & _M32)
        n >>= 32
        while n:
            words.append(n & _M32)
            n >>= 32
    return words


def _hashmix(value: np.ndarray, hash_const: int) -> tuple[np.ndarray, int]:
    # uint32 array arithmetic wraps modulo 2**32, as the C code's does
    value = value ^ np.uint32(hash_const)
    hash_const = (hash_const * _MULT_A) & _M32
    value = value * np.uint32(hash_const)
    return value ^ (value >> np.uint32(16)), hash_const


def _mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    r = np.uint32(_MIX_L) * x - np.uint32(_MIX_R) * y
    return r ^ (r >> np.uint32(16))


def _seed_sequence_states(entropy: np.ndarray) -> np.ndarray:
    """(n, L) uint32 entropy words → (n, 4) uint64: `SeedSequence(e).generate_state(4, uint64)`
    for each row e (the hash constants do not depend on the data, so rows go side by side)."""
    n, L = entropy.shape
    hc = _INIT_A
    mixer = []
    for i in range(_POOL):
        v, hc = _hashmix(entropy[:, i] if i < L else np.zeros(n, dtype=np.uint32), hc)
        mixer.append(v)
    for src in range(_POOL):
        for dst in range(_POOL):
            if src != dst:
                h, hc = _hashmix(mixer[src], hc)
                mixer[dst] = _mix(mixer[dst], h)
    for src in range(_POOL, L):
        for dst in range(_POOL):
            h, hc = _hashmix(entropy[:, src], hc)
            mixer[dst] = _mix(mixer[dst], h)
    hc = _INIT_B
    words = []
    for i in range(2 * _POOL):
        v = mixer[i % _POOL] ^ np.uint32(hc)
        hc = (hc * _MULT_B) & _M32
        v = v * np.uint32(hc)
        words.append(v ^ (v >> np.uint32(16)))
    w = np.stack(words, axis=1).astype(np.uint64)
    return w[:, 0::2] | (w[:, 1::2] << np.uint64(32))  # little-endian pairs of words


def _pcg64_first_double(state: list[int]) -> float:
    """`Generator(PCG64(seed words)).random()`: seed (state 0, one step, add, one step), one
    more step, the XSL-RR output, its top 53 bits."""
    initstate = (state[0] << 64) | state[1]
    inc = ((((state[2] << 64) | state[3]) << 1) | 1) & _M128
    s = (inc + initstate) & _M128
    s = (s * _PCG_MULT + inc) & _M128
    s = (s * _PCG_MULT + inc) & _M128
    x, rot = ((s >> 64) ^ s) & _M64, s >> 122
    out = ((x >> rot) | (x << ((64 - rot) & 63))) & _M64
    return (out >> 11) * (1.0 / 9007199254740992.0)


def _first_doubles(entropies: list[list[int]]) -> np.ndarray:
    """`np.random.default_rng(e).random()` for each entropy list e."""
    words = [_uint32_words(e) for e in entropies]
    out = np.empty(len(words))
    for length in sorted({len(w) for w in words}):
        rows = [i for i, w in enumerate(words) if len(w) == length]
        states = _seed_sequence_states(np.array([words[i] for i in rows], dtype=np.uint32))
        out[rows] = [_pcg64_first_double(st) for st in states.tolist()]
    return out
