"""Run I-EPOS on a dataset folder in I-EPOS's format with the Python API.

Prints the global cost of every iteration and the plan each agent selected, and writes both to
OUT/result.json:

    python3 examples/epos_dataset.py examples/epos-tiny [OUT] [--iterations 40] [--beta 0.3]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dorl_runtime.epos import EposConfig
from dorl_runtime.epos.dataset import read_dataset
from dorl_runtime.epos.fast import run_fast


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run I-EPOS on an I-EPOS dataset folder.")
    parser.add_argument("dataset", type=Path, help="folder with agent_<i>.plans files and one *.target")
    parser.add_argument("out", type=Path, nargs="?", default=Path("out/examples/epos-python"),
                        help="folder for result.json (default out/examples/epos-python)")
    parser.add_argument("--iterations", type=int, default=40)
    parser.add_argument("--beta", type=float, default=0.0,
                        help="weight of the agents' own plan costs against the goal, in [0, 1]")
    parser.add_argument("--seed", type=int, default=0, help="tie-breaking; 0 breaks ties as the Java I-EPOS does")
    args = parser.parse_args(argv)

    try:
        config = EposConfig(iterations=args.iterations, beta=args.beta, seed=args.seed)
        problem = read_dataset(args.dataset).problem()
    except ValueError as err:  # a malformed dataset or setting: the message names the file and line
        parser.error(str(err))
    result = run_fast(problem, config)

    print(f"{problem.agents} agents, plans of {problem.dim} values")
    for iteration, cost in enumerate(result.global_cost):
        print(f"iteration {iteration:3d}  global cost {cost:.6g}")
    print("selected plan of each agent:")
    for agent, plan in zip(problem.ids, result.final):
        print(f"  agent {agent:3d}  plan {plan}")

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "result.json").write_text(json.dumps({"agent_ids": list(problem.ids), **result.to_json()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
