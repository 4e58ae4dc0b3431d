"""`dorl epos run` on dataset files: the fast default selects what `--exact` (the reference path,
bit-identical with I-EPOS) selects, on random datasets of every kind and every global cost."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dorl_runtime.epos.costs import GLOBAL_COSTS
from dorl_runtime.epos.dataset import read_dataset, write_dataset
from dorl_runtime.epos.fast import GenericRun, run_fast
from dorl_runtime.epos.problem import EposConfig

ROOT = Path(__file__).resolve().parents[1]


def _dataset(folder: Path, kind: str, agents: int, plans: int, dim: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    data = {}
    for a in range(agents):
        n = int(rng.integers(1, plans + 1))  # ragged: agents with different plan counts
        if kind == "dense":
            values = rng.normal(size=(n, dim))
        elif kind == "sparse":  # 0/1, a few ones: the I-EPOS drone-like files
            values = np.zeros((n, dim))
            for row in values:
                row[rng.choice(dim, int(rng.integers(1, max(2, dim // 6) + 1)), replace=False)] = 1.0
        else:  # integer counts, mostly zero
            values = np.where(rng.random((n, dim)) < 0.15, rng.integers(1, 4, (n, dim)), 0).astype(np.float64)
        data[a] = (values, np.round(rng.random(n), 3))
    goal = rng.normal(0, 2, dim) if kind == "dense" else rng.integers(0, 3, dim).astype(np.float64)
    return write_dataset(folder, data, goal)


CASES = [(kind, cost, seed) for kind in ("dense", "sparse", "integer") for cost in GLOBAL_COSTS for seed in range(3)]


@pytest.mark.parametrize("kind,cost,seed", CASES, ids=lambda v: str(v))
def test_default_selects_what_exact_selects(tmp_path, kind, cost, seed):
    rng = np.random.default_rng(seed)
    agents, plans, dim = int(rng.integers(2, 40)), int(rng.integers(2, 24)), int(rng.integers(8, 120))
    data = read_dataset(_dataset(tmp_path, kind, agents, plans, dim, 100 * seed + len(cost)))
    weighted = seed == 2
    config = EposConfig(global_cost=cost, iterations=12, arithmetic="reference", seed=seed,
                        alpha=0.1 if weighted else 0.0, beta=0.3 if weighted else 0.0, children=2 + seed % 2)
    exact = GenericRun(data.problem(), config).run(measure_bytes=True, run=0)  # today's `--exact` path
    fast = run_fast(data.problem(sparse=True), config, measure_bytes=True)
    assert fast.selected == exact.selected
    assert fast.global_cost == exact.global_cost
    assert fast.local_cost == exact.local_cost and fast.unfairness == exact.unfairness
    assert (fast.messages, fast.bytes) == (exact.messages, exact.bytes)


def test_many_exact_ties_resolved_as_the_reference_does(tmp_path):
    # 0/1 plans with very few ones and a 0/1 goal: most candidates tie exactly in the moments and
    # the reference's rounding decides; the default must follow it, iteration after iteration
    rng = np.random.default_rng(5)
    data = {a: ((np.eye(60)[rng.choice(60, (16, 2))].sum(axis=1) > 0).astype(float), np.zeros(16)) for a in range(24)}
    folder = write_dataset(tmp_path, data, (rng.random(60) < 0.3).astype(float))
    ds = read_dataset(folder)
    for cost in ("var", "epos-rmse", "xcorr", "rss"):
        config = EposConfig(global_cost=cost, iterations=15, arithmetic="reference")
        exact = GenericRun(ds.problem(), config).run(measure_bytes=False, run=0)
        fast = run_fast(ds.problem(sparse=True), config)
        assert fast.selected == exact.selected and fast.global_cost == exact.global_cost


def test_integer_arithmetic_is_unchanged_by_the_reference_mode(tmp_path):
    # the drones' arithmetic (auto on sparse integer plans) still decides from moments alone
    ds = read_dataset(_dataset(tmp_path, "sparse", 12, 8, 40, 3))
    problem = ds.problem(sparse=True)
    auto = EposConfig(global_cost="var", iterations=8)
    assert problem.model(auto).integral
    integer = run_fast(problem, auto)
    again = run_fast(problem, dataclasses.replace(auto, arithmetic="integer"))
    assert integer.selected == again.selected


_ENTRY = "import sys; from dorl_runtime.cli.main import main; sys.exit(main(sys.argv[1:]))"


def test_cli_default_and_exact_agree(tmp_path):
    folder = _dataset(tmp_path, "sparse", 20, 10, 64, 9)
    outs = []
    for extra in ((), ("--exact",)):
        proc = subprocess.run([sys.executable, "-c", _ENTRY, "epos", "run", "--dataset", str(folder), "--global-cost",
                               "epos-rmse", "--iterations", "8", "--json", *extra],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert proc.returncode == 0, proc.stderr
        outs.append(json.loads(proc.stdout))
    for key in ("selected", "global_cost", "local_cost", "unfairness", "messages", "bytes"):
        assert outs[0][key] == outs[1][key]


def _ties_dataset(folder: Path, kind: str, agents: int, plans: int, dim: int, seed: int) -> Path:
    """Files shaped like the benchmark's, smaller: 0/1 plans with a handful of ones and a 0/1 goal
    (most candidates tie exactly in the moments), or integer plans with negative values too."""
    rng = np.random.default_rng(seed)
    data = {}
    for a in range(agents):
        values = np.zeros((plans, dim))
        for row in values:
            idx = rng.choice(dim, int(rng.integers(2, 7)), replace=False)
            row[idx] = 1.0 if kind == "ones" else rng.integers(-2, 4, idx.size)
        data[a] = (values, np.round(rng.random(plans), 2))
    goal = (rng.random(dim) < 0.3).astype(np.float64)
    return write_dataset(folder, data, goal)


TIE_CASES = [(kind, cost, seed) for kind in ("ones", "signed") for cost in GLOBAL_COSTS for seed in range(2)]


@pytest.mark.parametrize("kind,cost,seed", TIE_CASES, ids=lambda v: str(v))
def test_default_selects_what_exact_selects_through_convergence(tmp_path, kind, cost, seed):
    # long enough for the tree to settle: the default then reuses objectives whose bases did not
    # change and skips nodes whose children did not change; the selections must stay --exact's
    data = read_dataset(_ties_dataset(tmp_path, kind, 23 + 9 * seed, 24, 150, 7 * seed + len(cost)))
    beta = tuple(np.round(np.linspace(0.05, 0.4, data.problem().agents), 3)) if seed == 1 else 0.0
    config = EposConfig(global_cost=cost, iterations=30, arithmetic="reference", seed=seed, beta=beta,
                        alpha=0.05 if seed == 1 else 0.0, children=2 + seed)
    exact = GenericRun(data.problem(), config).run(measure_bytes=True, run=3)
    fast = run_fast(data.problem(sparse=True), config, measure_bytes=True, run=3)
    assert fast.selected == exact.selected
    assert fast.global_cost == exact.global_cost
    assert fast.local_cost == exact.local_cost and fast.unfairness == exact.unfairness
    assert (fast.messages, fast.bytes) == (exact.messages, exact.bytes)


@pytest.mark.parametrize("scan_rows", [0, 10**6], ids=["dims-first", "row-scan"])
def test_recomputations_select_the_same_in_either_layout(tmp_path, monkeypatch, scan_rows):
    # the default recomputes near ties either row by row or laid out dims-first (var from its
    # bases repeated per agent), by how many there are: both must add left to right, as --exact
    import dorl_runtime.epos.fast_sparse as fast_sparse

    monkeypatch.setattr(fast_sparse, "_SCAN_ROWS", scan_rows)
    data = read_dataset(_ties_dataset(tmp_path, "ones", 31, 24, 150, 4))
    for cost in ("var", "epos-rmse", "xcorr", "rss"):
        config = EposConfig(global_cost=cost, iterations=12, arithmetic="reference", seed=1)
        exact = GenericRun(data.problem(), config).run(measure_bytes=False, run=0)
        fast = run_fast(data.problem(sparse=True), config)
        assert fast.selected == exact.selected and fast.global_cost == exact.global_cost


@pytest.mark.parametrize("cost", GLOBAL_COSTS)
def test_leaves_switching_between_equal_plans(tmp_path, cost):
    # every plan repeated (the same vector, another cost) and plans of two ones: leaves keep
    # switching between plan indices with equal vectors while G stays the same, the case where the
    # default's leaves (whose base it never forms: G − the held plan) must tell a changed base
    # from a changed index; default and --exact must agree, bytes included
    rng = np.random.default_rng(11)
    dim, data = 40, {}
    for a in range(21):
        base = np.zeros((6, dim))
        for row in base:
            row[rng.choice(dim, 2, replace=False)] = 1.0
        values = np.concatenate([base, base[rng.permutation(6)]])
        data[a] = (values, np.round(rng.random(12), 2) * (a % 3 != 0))  # a third of agents: all costs 0
    folder = write_dataset(tmp_path, data, (rng.random(dim) < 0.3).astype(float))
    ds = read_dataset(folder)
    for alpha, beta in ((0.0, 0.0), (0.1, 0.2)):
        config = EposConfig(global_cost=cost, iterations=25, arithmetic="reference", seed=4, alpha=alpha, beta=beta)
        exact = GenericRun(ds.problem(), config).run(measure_bytes=True, run=0)
        fast = run_fast(ds.problem(sparse=True), config, measure_bytes=True)
        assert fast.selected == exact.selected and fast.global_cost == exact.global_cost
        assert (fast.messages, fast.bytes) == (exact.messages, exact.bytes)


@pytest.mark.parametrize("seed,cost", [(4, "var"), (7, "sqr"), (12, "var"), (7, "epos-rmse")])
def test_leaves_whose_swaps_leave_G_as_it_was(tmp_path, seed, cost):
    # plans of a single one in 5–6 dimensions: two leaves trading e_i for e_j leave G exactly as it
    # was while both bases change, so a leaf's base must count as changed when its held plan index
    # does, G or no G (a default that looked at G alone reused stale objectives on these seeds)
    rng = np.random.default_rng(seed)
    dim, agents = int(rng.integers(3, 7)), int(rng.integers(6, 30))
    plans = int(rng.integers(2, dim + 1))
    data = {a: (np.eye(dim)[rng.choice(dim, plans, replace=False)], np.zeros(plans)) for a in range(agents)}
    ds = read_dataset(write_dataset(tmp_path, data, (rng.random(dim) < 0.5).astype(float)))
    config = EposConfig(global_cost=cost, iterations=20, arithmetic="reference", seed=seed)
    exact = GenericRun(ds.problem(), config).run(measure_bytes=True, run=0)
    fast = run_fast(ds.problem(sparse=True), config, measure_bytes=True)
    assert fast.selected == exact.selected and fast.global_cost == exact.global_cost
    assert (fast.messages, fast.bytes) == (exact.messages, exact.bytes)
