"""EPOS timings and message sizes on drone-like plans (sparse 0/1, a 0/1 target).

    python benchmarks/bench_epos.py            # the targets: 16 and 1 024 agents
    python benchmarks/bench_epos.py --quick    # smaller, for a smoke run

A plan covers 64 cells × 30 minutes = 1 920 dimensions and senses one cell per minute of
hovering (10–27 ones). Prints, per size: the fast path's wall time for the whole run (best of a
few, since the machine is shared), the cores' time for the same run and whether both selected
the same plans, and the messages with their encoded bytes. The machine's load average is printed
with the figures: on 2 shared cores it moves the numbers a lot.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from dorl_runtime.epos.engine import run_cores
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.plans import PlanSet
from dorl_runtime.epos.problem import EposConfig, EposProblem

CELLS, SLOTS = 64, 30


def drone_problem(agents: int, plans: int = 64, seed: int = 0) -> EposProblem:
    rng = np.random.default_rng(seed)
    sets = []
    for _ in range(agents):
        ones = []
        for _ in range(plans):
            minutes = int(rng.integers(10, 28))
            start = int(rng.integers(0, SLOTS - minutes + 1))
            first, second = rng.integers(0, CELLS, 2)  # two visited cells, half the time each
            t = np.arange(start, start + minutes)
            ones.append(np.where(t < start + minutes // 2, first, second) * SLOTS + t)
        sets.append(PlanSet.from_ones(ones, np.round(rng.random(plans) * 0.7, 3), CELLS * SLOTS))
    goal = (rng.random(CELLS * SLOTS) < 0.3).astype(np.float64)
    return EposProblem(plans=tuple(sets), goal=goal)


def best_of(fn, repeats: int):
    """Best wall time and best CPU time of this thread over the repeats (load inflates both)."""
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.thread_time() - c0)
    return best, best_cpu, out


def bench(agents: int, iterations: int, repeats: int, cores: bool, beta: float) -> None:
    problem = drone_problem(agents)
    config = EposConfig(iterations=iterations, beta=beta)
    fast_s, fast_cpu, fast = best_of(lambda: run_fast(problem, config), repeats)
    line = (f"{agents:5d} agents × 64 plans × {problem.dim} dims × {iterations} iterations, β={beta}: "
            f"fast {fast_s * 1000:8.1f} ms (cpu {fast_cpu * 1000:.1f} ms)")
    if cores:
        cores_s, _, res = best_of(lambda: run_cores(problem, config), 1)
        same = res.selected == fast.selected and res.global_cost == fast.global_cost
        line += f" | cores {cores_s:6.2f} s, same selections: {same}"
        per = res.bytes / res.messages
        line += f"\n      messages {res.messages} ({2 * (agents - 1)} per iteration), {res.bytes} bytes, {per:.0f} per message"
    else:
        counted = run_fast(problem, config, measure_bytes=True)
        per = counted.bytes / counted.messages
        line += (f"\n      messages {counted.messages} ({2 * (agents - 1)} per iteration), {counted.bytes} bytes, "
                 f"{per:.0f} per message")
    line += f"\n      global cost (rmse) {fast.global_cost[0]:.4f} -> {fast.global_cost[-1]:.4f}"
    print(line, flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="Small sizes only.")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    if args.quick:
        bench(16, 10, 3, cores=True, beta=0.0)
        return
    bench(16, 40, args.repeats, cores=True, beta=0.0)
    bench(16, 40, args.repeats, cores=False, beta=0.3)
    bench(1024, 40, 2, cores=False, beta=0.0)
    bench(1024, 40, 2, cores=False, beta=0.3)
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
