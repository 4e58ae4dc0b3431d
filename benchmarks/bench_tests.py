"""Test-suite speed: the same tests in one process and on pytest-xdist workers, back to back.

`make test` runs `pytest -n auto --dist loadgroup` (tests/conftest.py keeps the real swarms on one
worker). This script runs a set of test files both ways in one go and prints wall time, CPU time
(this process's children: pytest, its workers and every command they start), the ratio of the wall
times and the load average before and after each run, so that the gain is read as a ratio measured
under the same load. Default: a sample of the suite's heavy files (swarms, PPO training, libsumo
builds, CLI subprocesses, EPOS); `--full` runs the whole suite both ways (about 10 minutes on 2
cores); `--workers N` sets -n (default auto).

    python benchmarks/bench_tests.py [--full] [--workers N] [tests/test_x.py ...]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = [
    "tests/test_swarm_faults.py",
    "tests/test_swarm_run.py",
    "tests/test_learner_toy.py",
    "tests/test_learner_resume.py",
    "tests/test_traffic_counting.py",
    "tests/test_epos_core.py",
    "tests/test_epos_fast.py",
    "tests/test_cli.py",
    "tests/test_plans.py",
]


def _load() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def _run(files: list[str], xdist: list[str]) -> tuple[float, float, str]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *xdist, *files],
                          cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    lines = [l for l in proc.stdout.splitlines() if re.search(r"\d+ (passed|failed)", l)]
    summary = lines[-1].strip("= ") if lines else f"pytest exited {proc.returncode}"
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-2000:])
    return wall, cpu, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", help="test files (default: a sample of heavy files)")
    ap.add_argument("--full", action="store_true", help="the whole suite (tests/), both ways")
    ap.add_argument("--workers", default="auto", help="pytest-xdist -n (default auto)")
    args = ap.parse_args()
    files = ["tests"] if args.full else (args.files or SAMPLE)
    print(f"test suite speed: {'the whole suite' if args.full else ' '.join(Path(f).name for f in files)}")
    print(f"  cores {os.cpu_count()}, load average {_load()}")
    rows = []
    for label, xdist in (("one process", ["-n", "0"]), (f"-n {args.workers} --dist loadgroup",
                                                          ["-n", args.workers, "--dist", "loadgroup"])):
        wall, cpu, summary = _run(files, xdist)
        rows.append(wall)
        print(f"  {label:<28} {wall:7.1f} s wall, {cpu:7.1f} s CPU  ({summary}; load after {_load()})")
    print(f"  ratio one process / xdist: {rows[0] / rows[1]:.2f}x")


if __name__ == "__main__":
    main()
