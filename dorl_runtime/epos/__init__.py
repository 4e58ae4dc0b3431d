"""EPOS / I-EPOS collective learning: agents choose one plan each so that the plans' sum matches a goal.

- `core.EposAgent`: the sans-I/O agent (`handle(event) -> effects`), I-EPOS's algorithm.
- `engine.run_cores`: U cores over an in-memory bus (faults for tests); `fast.run_fast`: the same
  selections computed level by level in numpy (`fast_sparse` for integer problems).
- `kernels`: the decision arithmetic itself, written once for the cores and the fast paths.
- `costs`, `tree`, `plans`, `rng`: the pure pieces; `wire`: bytes on the network.
- `dataset.read_dataset`: I-EPOS dataset folders; `selector.EposSelector`: the world model's selector.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult

__all__ = ["EposConfig", "EposProblem", "EposResult"]


def __getattr__(name: str):
    # resolved on first use, so that a light module of the package (cost_names, which
    # `dorl --help` reads) does not pay numpy's import through this file
    if name in __all__:
        from dorl_runtime.epos import problem  # numpy: ~0.1 s, only when EPOS is used

        return getattr(problem, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
