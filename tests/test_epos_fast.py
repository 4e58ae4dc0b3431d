"""The vectorised fast path selects exactly what the cores select, for the same seed, and counts
the bytes the cores' messages take without encoding them (`wire_size`)."""

import numpy as np
import pytest

from dorl_runtime.epos import wire, wire_size
from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.messages import Down, Up
from dorl_runtime.epos.problem import EposConfig
from dorl_runtime.epos.testing import check_result, random_problem

CASES = []
for seed in range(36):
    rng = np.random.default_rng(1000 + seed)
    CASES.append(dict(
        seed=seed,
        kind=("sparse", "dense")[seed % 2],
        agents=int(rng.integers(1, 40)),
        plans=int(rng.integers(1, 7)),
        dim=int(rng.integers(4, 30)),
        global_cost=("rmse", "var", "epos-rmse", "rss", "xcorr", "sqr")[seed % 6],
        local_cost=("disc", "index", "pref")[seed % 3],
        alpha=(0.0, 0.2)[(seed // 2) % 2],
        beta=(0.0, 0.3, tuple(np.round(rng.uniform(0.1, 0.6, 64), 2)))[seed % 3],
        children=int(rng.integers(1, 4)),
    ))


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['seed']}-{c['kind']}-{c['global_cost']}")
def test_fast_path_equals_cores(case):
    problem = random_problem(case["agents"], case["plans"], case["dim"], kind=case["kind"], seed=case["seed"],
                             ragged=True, ids=tuple(range(3, 3 + 2 * case["agents"], 2)))
    beta = case["beta"] if not isinstance(case["beta"], tuple) else case["beta"][: case["agents"]]
    config = EposConfig(global_cost=case["global_cost"], local_cost=case["local_cost"], alpha=case["alpha"],
                        beta=beta, children=case["children"], iterations=12, seed=case["seed"])
    cores = run_cores(problem, config)
    fast = run_fast(problem, config, measure_bytes=True)
    assert fast.selected == cores.selected
    assert fast.global_cost == cores.global_cost
    assert fast.local_cost == cores.local_cost and fast.unfairness == cores.unfairness
    assert (fast.messages, fast.bytes) == (cores.messages, cores.bytes)
    check_result(problem, config, fast, agents=problem.agents)


def test_drone_sized_problem_and_early_stop():
    problem = random_problem(64, 16, 240, seed=7)
    config = EposConfig(iterations=25, beta=0.2, converge_after=4)
    cores, fast = run_cores(problem, config), run_fast(problem, config)
    assert fast.selected == cores.selected and fast.global_cost == cores.global_cost
    assert fast.iterations == cores.iterations


def test_arithmetic_can_be_chosen():
    problem = random_problem(12, 5, 16, seed=2)
    for arithmetic in ("reference", "integer"):
        config = EposConfig(global_cost="var", iterations=8, arithmetic=arithmetic)
        assert run_fast(problem, config).selected == run_cores(problem, config).selected
    with pytest.raises(ValueError, match="arithmetic"):
        EposConfig(arithmetic="fast")


def test_storage_never_changes_a_decision_under_reference_arithmetic():
    # sparse plans and the same plans stored densely: identical runs, on the cores and fast path
    from dorl_runtime.epos.plans import PlanSet
    from dorl_runtime.epos.problem import EposProblem

    problem = random_problem(15, 6, 20, seed=5)
    dense = EposProblem(tuple(PlanSet.from_dense(p.as_dense(), p.costs) for p in problem.plans), problem.goal)
    for gc in ("rmse", "var", "epos-rmse"):
        config = EposConfig(global_cost=gc, arithmetic="reference", iterations=10, beta=0.2)
        a, b, c = run_cores(problem, config), run_cores(dense, config), run_fast(problem, config)
        assert a.selected == b.selected == c.selected
        assert a.global_cost == b.global_cost == c.global_cost


def _random_vector(rng, kind: str, dim: int) -> np.ndarray:
    """A vector meant to land on one wire kind (or near the boundary between two)."""
    v = np.zeros(dim)
    if kind == "zero":
        return v
    nnz = int(rng.integers(1, dim + 1)) if rng.random() < 0.5 else int(rng.integers(1, max(2, dim // 8)))
    idx = np.sort(rng.choice(dim, nnz, replace=False))
    if kind == "ones":
        v[idx] = 1.0
    elif kind == "int":
        scale = float(2 ** int(rng.choice([2, 7, 8, 15, 16, 31, 32, 50])))
        v[idx] = np.round(rng.uniform(-scale, scale, nnz))
        v[idx[0]] = scale - 1 if rng.random() < 0.5 else -scale  # the width boundaries themselves
    elif kind == "float":
        v[idx] = rng.normal(0, 10, nnz)
    else:  # integers and one non-integer (a float kind), or huge integers past 2^53
        v[idx] = rng.integers(-3, 4, nnz).astype(float)
        v[idx[-1]] = 0.5 if kind == "mixed" else 2.0**60
        if kind == "mixed" and rng.random() < 0.3:
            v[idx[-1]] = -0.0  # a negative zero counts as zero
    return v


@pytest.mark.parametrize("scalar_rows", [0, 4], ids=["arrays", "row-by-row"])
def test_analytic_message_sizes_equal_the_encoded_sizes(monkeypatch, scalar_rows):
    # both ways `vector_sizes` finishes (array formulas for many rows, plain Python for a few)
    monkeypatch.setattr(wire_size, "_SCALAR_ROWS", scalar_rows)
    rng = np.random.default_rng(11)
    kinds = ("zero", "ones", "int", "float", "mixed", "huge")
    seen = set()
    for trial in range(400):
        dim = int(rng.choice([1, 3, 17, 255, 256, 300, 1920, 70000]))
        vecs = np.stack([_random_vector(rng, kinds[(trial + j) % len(kinds)], dim) for j in range(4)])
        if dim > 300 and rng.random() < 0.5:  # long gaps: gap widths of 2 and 4 bytes
            vecs[:, : dim - 1] = 0.0
        sizes = wire_size.vector_sizes(vecs)
        for v, size in zip(vecs, sizes):
            seen.add(wire.encode_vector(v)[0])
            run, epoch, it, sender = (int(rng.choice([0, 1, 127, 128, 70000, -1, -33, -40000, 2**40, -(2**40)]))
                                      for _ in range(4))
            epoch, it = abs(epoch), abs(it)
            count = int(rng.integers(1, 2**20))
            up = Up(run, epoch, it, sender, count, v, float(rng.normal()), float(rng.normal()))
            down = Down(run, epoch, it, sender, count, bool(rng.random() < 0.5), bool(rng.random() < 0.5), v,
                        float(rng.normal()), float(rng.normal()))
            assert wire_size.up_size(run, epoch, it, sender, count, size) == len(wire.encode(up))
            assert wire_size.down_size(run, epoch, it, sender, count, size) == len(wire.encode(down))
    assert seen == set(range(5))  # every vector kind was exercised


def test_fast_path_byte_count_equals_the_cores_encoded_bytes():
    # the cores encode every message they send; ids past 127 and 255 widen the sender fields
    for kind, seed, first in (("sparse", 1, 0), ("dense", 2, 120), ("sparse", 3, 250), ("sparse", 4, 65530)):
        problem = random_problem(21, 5, 300, kind=kind, seed=seed, ids=tuple(range(first, first + 42, 2)))
        config = EposConfig(global_cost="var", iterations=6, seed=seed)
        assert run_fast(problem, config, measure_bytes=True).bytes == run_cores(problem, config).bytes


@pytest.mark.parametrize("rows", [1, 2, 5, 6, 7, 40])
def test_reference_recomputation_sums_left_to_right(rows):
    # the default path's exact recomputations stand in for the reference's `for` loop: each row
    # must be added strictly left to right, whichever layout `_left_to_right` picks for its size
    from dorl_runtime.epos.fast_sparse import _left_to_right

    rng = np.random.default_rng(rows)
    # magnitudes spread over many binades: reordering the additions changes the last bits
    terms = rng.random((rows, 1920)) * 10.0 ** rng.integers(-8, 8, (rows, 1920))
    loop = []
    for row in terms.tolist():
        total = 0.0
        for t in row:
            total += t
        loop.append(total)
    assert _left_to_right(terms).tolist() == loop
    assert np.sum(terms, axis=1).tolist() != loop  # numpy's pairwise sum would not do
