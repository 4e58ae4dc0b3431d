"""What leaving costs a `dorl` process that imported torch (`dorl train`, `dorl learner`, MAPPO):
`cli.main.entry` (exit handlers, then `os._exit`) against `main` + `sys.exit` (the interpreter's
module teardown), side by side in one run.

    python benchmarks/bench_exit.py            # 5 runs of each, alternated
    python benchmarks/bench_exit.py --runs 9

Each run is a fresh process that imports torch and runs `dorl config show`; it prints the clock
as its command returns, and the parent notes when the process is gone. Printed per way out: the
median time from the command's return to the process's end, and the median CPU time of the
whole process (the parent's RUSAGE_CHILDREN), with the load average.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time

PROGRAM = """
import sys, time
import torch
from dorl_runtime.cli import main as m

def stamp():
    sys.stderr.write(repr(time.time()) + "\\n")

sys.argv = ["dorl", "config", "show"]
if MODE == "entry":
    inner = m.main

    def timed():
        code = inner()
        stamp()
        return code

    m.main = timed  # entry() calls main() by its module name
    m.entry()
else:
    code = m.main()
    stamp()
    sys.exit(code)
"""


def one(mode: str) -> tuple[float, float]:
    """(seconds from the command's return to the process's end, the process's CPU seconds)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    code = f"MODE = {mode!r}\n" + PROGRAM
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    gone = time.time()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    returned = float(proc.stderr.strip().splitlines()[-1])
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return gone - returned, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="Runs of each way out (default 5), alternated.")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    got: dict[str, list[tuple[float, float]]] = {"entry": [], "main": []}
    for _ in range(args.runs):
        for mode in got:
            got[mode].append(one(mode))
    print(f"exit of a dorl process that imported torch, {args.runs} runs each, alternated; "
          f"load average {load0:.1f} → {os.getloadavg()[0]:.1f}")
    for mode, label in (("main", "main + sys.exit (teardown)"), ("entry", "entry (exit handlers, os._exit)")):
        exits, cpus = zip(*got[mode])
        print(f"  {label:>34}: leaving {statistics.median(exits) * 1e3:6.0f} ms, "
              f"process CPU {statistics.median(cpus):.2f} s")
    saved = statistics.median(e for e, _ in got["main"]) - statistics.median(e for e, _ in got["entry"])
    cpu = statistics.median(c for _, c in got["main"]) - statistics.median(c for _, c in got["entry"])
    print(f"  saved per process: {saved * 1e3:.0f} ms of wall time, {cpu:.2f} s of CPU")


if __name__ == "__main__":
    main()
