"""EPOS timings and message sizes on drone-like plans (sparse 0/1, a 0/1 target).

    python benchmarks/bench_epos.py            # the targets: 16 and 1 024 agents
    python benchmarks/bench_epos.py --quick    # smaller, for a smoke run
    python benchmarks/bench_epos.py --periods 25 --compare /tmp/old-checkout --pairs 3

--periods: the calls training makes — the EPOS problems of 25 episodes × 8 periods of a World
(16 drones, dense testbed, random directions, fixed seeds) — timed per call (best of --repeats,
thread CPU), with the part spent in the sparse path's set-up (`SparseRun(...)`) apart; with
--compare, alternated with another checkout's code in fresh processes, pair by pair, which
also checks that both select the same plans.

A plan covers 64 cells × 30 minutes = 1 920 dimensions and senses one cell per minute of
hovering (10–27 ones). Prints, per size: the fast path's wall time for the whole run (best of a
few, since the machine is shared), the cores' time for the same run and whether both selected
the same plans, and the messages with their encoded bytes. The machine's load average is printed
with the figures: on 2 shared cores it moves the numbers a lot.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

from checkout_ab import run_json, versions  # benchmarks/, beside this script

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


def world_calls(episodes: int):
    """The selector and its (candidates, goal, seed) of every period of `episodes` episodes."""
    from dorl_runtime.config import ScenarioConfig
    from dorl_runtime.env.traffic.testbed import load_testbed
    from dorl_runtime.env.world import World
    from dorl_runtime.methods.selectors import make_selector

    cfg = ScenarioConfig(drones=16, periods=8)
    selector = make_selector("auto", cfg)
    calls = []

    class Recording:
        def select(self, candidates, goal, *, seed):
            calls.append((candidates, goal.copy(), seed))
            return selector.select(candidates, goal, seed=seed)

    world = World(cfg, load_testbed("dense").values, Recording())
    rng = np.random.default_rng(1)
    for ep in range(episodes):
        world.reset(seed=ep)
        while not world.done:
            world.step(rng.integers(0, 9, size=world.U))
    return selector, calls


def periods(episodes: int, repeats: int) -> dict:
    """Per-call thread CPU of the training's EPOS calls: the whole `select`, and the set-up."""
    from dorl_runtime.epos.fast_sparse import SparseRun

    selector, calls = world_calls(episodes)
    problems = [(EposProblem(plans=tuple(PlanSet.from_padded(c.padded, c.costs, c.dim) for c in cands), goal=goal),
                 selector.config(seed)) for cands, goal, seed in calls]
    chosen = []
    _, select_s, _ = best_of(lambda: chosen.append([selector.select(c, g, seed=s).indices for c, g, s in calls]),
                             repeats)
    _, setup_s, _ = best_of(lambda: [SparseRun(p, c) for p, c in problems], repeats)
    digest = hashlib.sha256(repr(chosen[0]).encode()).hexdigest()[:16]
    assert all(c == chosen[0] for c in chosen), "selections changed between repeats"
    return {"calls": len(calls), "select_ms": 1e3 * select_s / len(calls), "setup_ms": 1e3 * setup_s / len(calls),
            "selections": digest, "load": os.getloadavg()[0]}


def compare(args) -> None:
    """Alternate the other checkout's --periods run and this one's in fresh processes."""
    code = versions(args.compare, __file__)
    print(f"before: {code['before']}\nafter:  {code['after']}\nload average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores; per call: thread CPU, best of {args.repeats}")
    ratios = []
    for pair in range(1, args.pairs + 1):
        got = {}
        for name, root in code.items():
            r = got[name] = run_json(__file__, root, ["--periods", str(args.periods), "--repeats", str(args.repeats)],
                                     name)
            print(f"{pair:>4} {name:7} load {r['load']:5.2f}: select {r['select_ms']:6.3f} ms/call, "
                  f"of which set-up {r['setup_ms']:6.3f} ms ({r['calls']} calls, selections {r['selections']})",
                  flush=True)
        same = got["before"]["selections"] == got["after"]["selections"]
        ratios.append((got["after"]["select_ms"] / got["before"]["select_ms"],
                       got["after"]["setup_ms"] / got["before"]["setup_ms"]))
        print(f"     after / before: select {ratios[-1][0]:.2f}, set-up {ratios[-1][1]:.2f}; same selections: {same}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="Small sizes only.")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--periods", type=int, default=0, metavar="EPISODES",
                    help="Time the EPOS calls of this many World episodes (training's calls).")
    ap.add_argument("--compare", metavar="CHECKOUT", help="With --periods: alternate another checkout's code.")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.periods:
        if args.compare:
            compare(args)
        elif args.json:
            print(json.dumps(periods(args.periods, args.repeats)))
        else:
            print(periods(args.periods, args.repeats))
        return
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
