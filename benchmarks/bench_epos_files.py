"""`dorl epos run` on I-EPOS dataset files: per-iteration time of the default and `--exact` paths,
every global cost, 16 and 64 agents, optionally beside the reference I-EPOS on the same files.

    python benchmarks/bench_epos_files.py                        # ours only
    python benchmarks/bench_epos_files.py --reference EPOS.jar   # and I-EPOS (Java), same files
    python benchmarks/bench_epos_files.py --quick                # 16 agents, 10 iterations

The datasets are written with the project's own writer (`epos/dataset.py: write_dataset`) into a
temporary folder: 64 plans × 1 920 dimensions an agent, sparse 0/1 plans with about 9 ones
(6–12), plan costs in [0, 1), a 0/1 goal (30 % ones). For each size and global cost it prints:
parsing (`read_dataset` + `problem`, reported apart), then per iteration the default path and
`--exact` exactly as `dorl epos run` calls them (`run_fast(..., measure_bytes=True)`), the default's
CPU time (this thread's, best of the runs: the wall time on a shared machine includes waiting
for a core), the default's decisions alone (without the byte count), whether default and
`--exact` selected the same plans with the same costs and byte counts, and with `--reference`
the reference's per iteration (its run at N = 201 iterations minus its run at 1, over N − 1: JVM
start-up and parsing cancel out) and whether it selected the same plans. The reference is I-EPOS built locally from
github.com/epournaras/EPOS with `mvn package` (the jar is never committed); its `RMSE` is our
`epos-rmse` and it has no plain `rmse`. Load averages are printed with the figures.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from dorl_runtime.epos.dataset import read_dataset, write_dataset
from dorl_runtime.epos.fast import run_fast
from dorl_runtime.epos.problem import EposConfig

PLANS, DIM = 64, 1920
COSTS = ("rmse", "sqr", "var", "epos-rmse", "xcorr", "rss")
JAVA_NAME = {"sqr": "SQR", "var": "VAR", "epos-rmse": "RMSE", "xcorr": "XCORR", "rss": "RSS"}


def write_files(folder: Path, agents: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    plans = {}
    for a in range(agents):
        v = np.zeros((PLANS, DIM))
        for l in range(PLANS):
            v[l, rng.choice(DIM, int(rng.integers(6, 13)), replace=False)] = 1.0
        plans[a] = (v, np.round(rng.random(PLANS), 4))
    goal = (rng.random(DIM) < 0.3).astype(np.float64)
    return write_dataset(folder, plans, goal)


def load(agents: int) -> str:
    return f"load {os.getloadavg()[0]:.2f} ({agents} agents)"


def ours(folder: Path, cost: str, iterations: int, exact: bool, measure_bytes: bool = True):
    """`dorl epos run`'s code path after parsing: (result, wall seconds, this thread's CPU seconds)."""
    data = read_dataset(folder)
    problem = data.problem(sparse=not exact)
    config = dataclasses.replace(EposConfig(global_cost=cost, iterations=iterations), arithmetic="reference")
    c0, t0 = time.thread_time(), time.perf_counter()
    result = run_fast(problem, config, measure_bytes=measure_bytes)
    return result, time.perf_counter() - t0, time.thread_time() - c0


def best(fn, repeats: int):
    """The fastest of `repeats` runs, wall and CPU time each (the machine is shared: the least
    disturbed run is the closest to the code's own cost)."""
    out, secs, cpu = fn()
    for _ in range(repeats - 1):
        r, s, c = fn()
        if s < secs:
            out, secs = r, s
        cpu = min(cpu, c)
    return out, secs, cpu


# --- the reference ---------------------------------------------------------------------------------


def _properties(template: str, values: dict[str, object]) -> str:
    for key, value in values.items():
        template, n = re.subn(rf"^{re.escape(key)}\s*=.*$", f"{key}={value}", template, flags=re.M)
        if n == 0:
            template += f"\n{key}={value}\n"
    for logger in re.findall(r"^(logger\.\w+)\s*=", template, flags=re.M):
        on = logger in ("logger.GlobalCostLogger", "logger.SelectedPlanLogger")
        template = re.sub(rf"^{re.escape(logger)}\s*=.*$", f"{logger}={'true' if on else 'false'}", template, flags=re.M)
    return template


def reference(jar: Path, conf: Path, work: Path, folder: Path, agents: int, cost: str, iterations: int):
    """Run I-EPOS on the folder: (selected plans per iteration, global costs, wall seconds)."""
    name = folder.name
    (work / "datasets").mkdir(parents=True, exist_ok=True)
    if not (work / "datasets" / name).exists():  # a copy: I-EPOS's file walk does not follow links
        shutil.copytree(folder, work / "datasets" / name)
    (work / "conf").mkdir(exist_ok=True)
    for f in ("log4j.properties", "protopeer.conf", "measurement.conf"):
        shutil.copy(conf / f, work / "conf" / f)
    props = _properties((conf / "epos.properties").read_text(), dict(
        dataset=name, numSimulations=1, numIterations=iterations, numAgents=agents, numPlans=PLANS,
        numChildren=2, planDim=DIM, globalCostFunction=JAVA_NAME[cost], localCostFunction="DISC",
        weightsString='"0.0,0.0"', strategy="never"))
    (work / "conf" / "epos.properties").write_text(props)
    shutil.rmtree(work / "output", ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run(["java", "-jar", str(jar), "conf/epos.properties"], cwd=work, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    out = next((work / "output").iterdir())
    with open(out / "selected-plans.csv") as fh:
        selected = [tuple(int(x) for x in row[2:]) for row in list(csv.reader(fh))[1:]]
    with open(out / "global-cost.csv") as fh:
        costs = [float(row[3]) for row in list(csv.reader(fh))[1:]]
    return selected, costs, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", type=Path, default=None, metavar="JAR",
                    help="I-EPOS jar (mvn package in a checkout of github.com/epournaras/EPOS).")
    ap.add_argument("--reference-conf", type=Path, default=None, metavar="DIR",
                    help="The checkout's conf/ folder (default: ../../conf beside target/ of the jar).")
    ap.add_argument("--quick", action="store_true", help="16 agents, 10 iterations.")
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--reference-iterations", type=int, default=201,
                    help="Iterations of the reference's long run (its start-up is seconds: the difference "
                    "with a 1-iteration run needs many iterations to rise above the noise).")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--costs", default=",".join(COSTS))
    ap.add_argument("--agents", default="16,64")
    args = ap.parse_args()
    sizes = [16] if args.quick else [int(a) for a in args.agents.split(",")]
    iterations = 10 if args.quick else args.iterations
    costs = args.costs.split(",")
    conf = args.reference_conf or (args.reference.resolve().parent.parent / "conf" if args.reference else None)
    print(f"{os.cpu_count()} cores, {load(0).split(' (')[0]} at start; {iterations} iterations; per-iteration "
          f"figures are the best of {args.repeats} runs")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for agents in sizes:
            folder = write_files(tmp / f"files{agents}", agents)
            t0 = time.perf_counter()
            data = read_dataset(folder)
            t1 = time.perf_counter()
            data.problem(sparse=True)
            t2 = time.perf_counter()
            print(f"\n{agents} agents x {PLANS} plans x {DIM} dims: parse {1000 * (t1 - t0):.0f} ms, "
                  f"sparse problem {1000 * (t2 - t1):.0f} ms  [{load(agents)}]")
            print(f"  {'cost':10s} {'default':>10s} {'(cpu)':>10s} {'decisions':>10s} {'--exact':>10s} "
                  f"{'exact/def':>9s} same"
                  + ("   reference  ref/def  ref same" if args.reference else ""))
            for cost in costs:
                fast, t_fast, c_fast = best(lambda: ours(folder, cost, iterations, exact=False), args.repeats)
                _, t_dec, _ = best(lambda: ours(folder, cost, iterations, exact=False, measure_bytes=False),
                                   args.repeats)
                exact, t_exact, _ = best(lambda: ours(folder, cost, iterations, exact=True), 1)
                same = (fast.selected == exact.selected and fast.global_cost == exact.global_cost
                        and fast.bytes == exact.bytes)
                per = lambda s: 1000 * s / fast.iterations  # noqa: E731
                line = (f"  {cost:10s} {per(t_fast):8.2f}ms {per(c_fast):8.2f}ms {per(t_dec):8.2f}ms "
                        f"{per(t_exact):8.1f}ms "
                        f"{t_exact / t_fast:8.1f}x {same}")
                if args.reference and cost in JAVA_NAME:
                    work = tmp / "reference"
                    n_ref = max(iterations, args.reference_iterations)
                    sel, gcs, wall_n = reference(args.reference, conf, work, folder, agents, cost, n_ref)
                    _, _, wall_1 = reference(args.reference, conf, work, folder, agents, cost, 1)
                    ref_per = 1000 * (wall_n - wall_1) / (n_ref - 1)
                    ref_same = sel[:iterations] == fast.selected and gcs[:iterations] == fast.global_cost
                    line += f"   {ref_per:8.1f}ms {ref_per / per(t_fast):6.1f}x  {ref_same}"
                elif args.reference:
                    line += "   (no counterpart in I-EPOS)"
                print(line + f"  [{load(agents)}]", flush=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
