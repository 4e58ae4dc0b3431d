"""EPOS / I-EPOS collective learning: agents choose one plan each so that the plans' sum matches a goal.

- `core.EposAgent`: the sans-I/O agent (`handle(event) -> effects`), I-EPOS's algorithm.
- `engine.run_cores`: U cores over an in-memory bus (faults for tests); `fast.run_fast`: the same
  selections computed level by level in numpy (`fast_sparse` for integer problems).
- `kernels`: the decision arithmetic itself, written once for the cores and the fast paths.
- `costs`, `tree`, `plans`, `rng`: the pure pieces; `wire`: bytes on the network.
- `dataset.read_dataset`: I-EPOS dataset folders; `selector.EposSelector`: the world model's selector.
"""

from dorl_runtime.epos.problem import EposConfig, EposProblem, EposResult

__all__ = ["EposConfig", "EposProblem", "EposResult"]
