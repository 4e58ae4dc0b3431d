"""The vectorised fast path selects exactly what the cores select, for the same seed."""

import numpy as np
import pytest

from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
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
