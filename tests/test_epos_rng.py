"""The tie-break generator is java.util.Random to the bit, and ties are broken as I-EPOS does."""

import numpy as np
import pytest

from dorl_runtime.epos.kernels import reservoir_argmin, reservoir_argmin_rows
from dorl_runtime.epos.rng import JavaRandom, JavaRandomBank, agent_rng, agent_seed


def test_matches_java_util_random():
    # printed by OpenJDK 17: new Random(0).nextLong() x3, new Random(42).nextDouble() x3
    r = JavaRandom(0)
    assert [r.next_long() for _ in range(3)] == [-4962768465676381896, 4437113781045784766, -6688467811848818630]
    q = JavaRandom(42)
    assert [q.next_double() for _ in range(3)] == [0.7275636800328681, 0.6832234717598454, 0.30871945533265976]
    s = JavaRandom(7)
    s.next_double()
    assert s.next_long() == -4627004027837150407


def test_agent_seeds_follow_the_references_master_generator():
    # I-EPOS seeds agent i with the i-th nextLong() of Random(0)
    assert [agent_seed(0, i) for i in range(3)] == [-4962768465676381896, 4437113781045784766, -6688467811848818630]
    assert agent_seed(5, 1000) == _nth_long(5, 1000)
    assert JavaRandom(-4962768465676381896).next_double() == 0.26044200501959935
    with pytest.raises(ValueError):
        agent_seed(0, -1)


def _nth_long(seed, n):
    r = JavaRandom(seed)
    for _ in range(n):
        r.next_long()
    return r.next_long()


def test_batched_draws_equal_scalar_draws():
    a, b = JavaRandom(9), JavaRandom(9)
    assert a.random(300).tolist() == [b.next_double() for _ in range(300)]
    for n in range(12):  # the few draws of a tie-break take a scalar path
        got = a.random(n)
        assert got.dtype == np.float64 and got.tolist() == [b.next_double() for _ in range(n)]
    bank = JavaRandomBank([3, 4, 5])
    singles = [JavaRandom(s) for s in (3, 4, 5)]
    u = bank.draws(np.array([0, 2]), np.array([4, 2]))
    assert u[0].tolist() == singles[0].random(4).tolist()
    assert u[1, :2].tolist() == singles[2].random(2).tolist()
    assert [int(s) for s in bank.state] == [r._state for r in singles]


def test_argmin_takes_the_unique_minimum_without_drawing():
    r = JavaRandom(1)
    state = r._state
    assert reservoir_argmin(np.array([3.0, 1.0, 2.0]), r) == 1
    assert r._state == state


def test_ties_are_drawn_as_the_reference_scan_does():
    # costs 5, 5, 3, 3: a draw for the tie at 5 (consumed though 5 is later beaten), one for 3
    r, ref = JavaRandom(11), JavaRandom(11)
    u = [ref.next_double(), ref.next_double()]
    expected = 3 if u[1] <= 1 / 2 else 2
    assert reservoir_argmin(np.array([5.0, 5.0, 3.0, 3.0]), r) == expected
    assert r._state == ref._state


def test_ties_are_uniform():
    r = agent_rng(0, 3)
    picks = [reservoir_argmin(np.array([1.0, 0.0, 0.0, 2.0, 0.0]), r) for _ in range(3000)]
    counts = np.bincount(picks, minlength=5)
    assert counts[0] == counts[3] == 0
    assert np.all(np.abs(counts[[1, 2, 4]] - 1000) < 120)


@pytest.mark.parametrize("cutoff", [0, 10_000], ids=["vectorised", "scan"])
def test_rows_version_equals_the_scalar_version(monkeypatch, cutoff):
    import dorl_runtime.epos.kernels as kernels

    monkeypatch.setattr(kernels, "_SCAN_CUTOFF", cutoff)  # both strategies, same answers
    rng = np.random.default_rng(0)
    for trial in range(100):
        b, l = int(rng.integers(1, 12)), int(rng.integers(2, 20))
        v = rng.integers(0, 3, (b, l)).astype(float)
        v[:, l // 2 :][rng.random((b, l - l // 2)) < 0.3] = np.inf  # padding-like entries
        seeds = [agent_seed(trial, i) for i in range(b)]
        bank, singles = JavaRandomBank(seeds), [JavaRandom(s) for s in seeds]
        got = reservoir_argmin_rows(v, bank, np.arange(b))
        assert got.tolist() == [reservoir_argmin(v[i], singles[i]) for i in range(b)]
        assert [int(s) for s in bank.state] == [s._state for s in singles]


def test_no_finite_candidate_is_an_error():
    with pytest.raises(ValueError, match="finite"):
        reservoir_argmin(np.array([np.nan, np.inf]), JavaRandom(0))


def test_rows_version_handles_very_long_rows(monkeypatch):
    import dorl_runtime.epos.kernels as kernels

    monkeypatch.setattr(kernels, "_THRESHOLDS", kernels._THRESHOLDS[:1])  # as if rows were > 4 097 long
    monkeypatch.setattr(kernels, "_SCAN_CUTOFF", 0)
    rng = np.random.default_rng(1)
    v = rng.integers(0, 2, (6, 12)).astype(float)
    seeds = [agent_seed(9, i) for i in range(6)]
    got = reservoir_argmin_rows(v, JavaRandomBank(seeds), np.arange(6))
    assert got.tolist() == [reservoir_argmin(v[i], JavaRandom(s)) for i, s in enumerate(seeds)]
