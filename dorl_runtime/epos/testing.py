"""Problem generators, a brute-force optimum and result checks, for tests of EPOS and its drivers.

Importable so that other drivers (the Zenoh runtime) can check themselves the same way.
"""

from __future__ import annotations

import itertools

import numpy as np

from dorl_runtime.epos.costs import DIRECT
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult


def random_problem(agents: int, plans: int, dim: int, *, kind: str = "sparse", seed: int = 0,
                   ragged: bool = False, ids: tuple[int, ...] = ()) -> EposProblem:
    """`sparse`: 0/1 plans with a few ones and an integer goal (drones); `dense`: real values."""
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(agents):
        n = int(rng.integers(1, plans + 1)) if ragged else plans
        costs = np.round(rng.random(n), 2)
        if kind == "sparse":
            ones = [rng.choice(dim, int(rng.integers(1, max(2, dim // 4) + 1)), replace=False) for _ in range(n)]
            sets.append(PlanSet.from_ones(ones, costs, dim))
        elif kind == "dense":
            sets.append(PlanSet.from_dense(rng.normal(size=(n, dim)), costs))
        else:
            raise ValueError(f"kind must be sparse or dense, got {kind!r}")
    if kind == "sparse":
        goal = rng.integers(0, 3, dim).astype(np.float64)
    else:
        goal = rng.normal(0, 2, dim)
    return EposProblem(plans=tuple(sets), goal=goal, ids=ids)


def separable_problem(agents: int, plans: int, cells: int = 3, *, seed: int = 0) -> EposProblem:
    """Each agent's plans touch only its own cells, so the best joint choice is each agent's own
    best: an instance where EPOS must find the optimum."""
    rng = np.random.default_rng(seed)
    dim = agents * cells
    sets = []
    for a in range(agents):
        ones = [a * cells + rng.choice(cells, int(rng.integers(1, cells + 1)), replace=False) for _ in range(plans)]
        sets.append(PlanSet.from_ones(ones, np.round(rng.random(plans), 2), dim))
    return EposProblem(plans=tuple(sets), goal=rng.integers(0, 2, dim).astype(np.float64))


def brute_force(problem: EposProblem, global_cost: str) -> tuple[float, tuple[int, ...]]:
    """The lowest global cost over every combination of plans (tiny problems only)."""
    count = int(np.prod([len(p) for p in problem.plans]))
    if count > 200_000:
        raise ValueError(f"{count} combinations is too many to enumerate")
    vectors = [np.stack([ps.vector(l) for l in range(len(ps))]) for ps in problem.plans]
    best, arg = np.inf, ()
    for combo in itertools.product(*[range(len(p)) for p in problem.plans]):
        x = sum(v[l] for v, l in zip(vectors, combo))
        c = DIRECT[global_cost](x, problem.goal)
        if c < best - 1e-12:
            best, arg = c, combo
    return float(best), arg


def check_result(problem: EposProblem, config: EposConfig, result: EposResult, *, agents: int | None = None) -> None:
    """Invariants every EPOS run satisfies; the messages hold for fault-free runs of `agents`."""
    assert result.iterations >= 1, "no iteration was recorded"
    for sel in result.selected:
        assert len(sel) == problem.agents, "one plan index per agent"
        assert all(-1 <= s < len(p) for s, p in zip(sel, problem.plans)), "a plan index is out of range"
    live = [i for i, s in enumerate(result.final) if s >= 0]
    x = np.zeros(problem.dim)
    for i in live:
        x += problem.plans[i].vector(result.final[i])
    np.testing.assert_allclose(result.global_response, x, rtol=1e-9, atol=1e-9,
                               err_msg="the global response must be the sum of the selected plans")
    if agents is not None:
        assert result.messages == 2 * (agents - 1) * result.iterations, "2·(U − 1) messages per iteration"
