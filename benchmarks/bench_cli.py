"""Start-up of the `dorl` command: `dorl --help` and every sub-command's `--help`, fresh processes.

    python benchmarks/bench_cli.py                    # 9 runs of each command
    python benchmarks/bench_cli.py --runs 3           # quicker
    git archive HEAD dorl_runtime | tar -x -C /tmp/base
    python benchmarks/bench_cli.py --baseline /tmp/base   # and an older dorl_runtime, same run

Each command is a new `python -m dorl_runtime ... --help` process (what a user waits for), run N
times; the commands take turns (round robin), so a burst of load on the shared machine falls on
all of them alike. Printed side by side, per command: the median and the fastest wall time, the
median over the interpreter's own start (`python -c pass`, the floor), the ratio to the floor, the
goal (0.3 s) and whether the median meets it, and the heavy modules the command imported (read
from one `-X importtime` run). With --baseline DIR (a folder holding another `dorl_runtime`,
e.g. the last commit's), every command also runs against that code in the same round robin, and
the speed-up (baseline median / median) is printed beside it. The load average is printed before
and after: on 2 shared cores it moves the figures, never the ratios much.

Every process runs from a neutral folder with PYTHONPATH naming the code it times (this
checkout, or the baseline), so neither the current folder nor the editable install decides.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_S = 0.3
# the imports a `--help` must not need (each costs from ~30 ms to seconds)
HEAVY = ("torch", "zenoh", "numpy", "scipy", "pydantic", "structlog", "rich", "yaml", "matplotlib", "asyncio",
         "libsumo", "tensorboard")
REPO = Path(__file__).resolve().parents[1]
PY = [sys.executable]
DORL = [*PY, "-m", "dorl_runtime"]
COMMANDS: list[tuple[str, list[str]]] = [
    ("python -c pass (floor)", [*PY, "-c", "pass"]),
    ("dorl --help", [*DORL, "--help"]),
    *[(f"dorl {c} --help", [*DORL, *c.split(), "--help"]) for c in (
        "demo", "traffic", "traffic build", "traffic info", "config", "epos", "epos run", "router", "agent",
        "swarm", "swarm up", "swarm run", "train", "evaluate", "experiment")],
    ("python -m dorl_runtime.agent --help", [*PY, "-m", "dorl_runtime.agent", "--help"]),
]


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f} (1, 5, 15 min) on {os.cpu_count()} cores"


def wall(cmd: list[str], code: Path, cwd: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(code)}
    t = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, env=env, cwd=cwd)
    return time.perf_counter() - t


def heavy_imports(cmd: list[str], code: Path, cwd: str) -> list[str]:
    """The HEAVY top-level packages the command imports, from one `-X importtime` run."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    proc = subprocess.run([cmd[0], "-X", "importtime", *cmd[1:]], capture_output=True, text=True, check=True,
                          env=env, cwd=cwd)
    names = {line.rpartition("|")[2].strip().split(".")[0] for line in proc.stderr.splitlines()
             if line.startswith("import time:")}
    return [h for h in HEAVY if h in names]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=9, help="Runs of each command (default 9).")
    ap.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                    help="A folder holding another dorl_runtime package, timed in the same run.")
    args = ap.parse_args()
    if args.baseline is not None and not (args.baseline / "dorl_runtime" / "__init__.py").is_file():
        ap.error(f"--baseline {args.baseline}: no dorl_runtime package there")
    codes = {"now": REPO} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    cwd = tempfile.mkdtemp(prefix="bench-cli-")
    print(f"load average before: {load()}")
    for code in codes.values():  # warm the file cache and the .pyc files once
        for _, cmd in COMMANDS:
            wall(cmd, code, cwd)
    times: dict[tuple[str, str], list[float]] = {(c, name): [] for c in codes for name, _ in COMMANDS}
    for _ in range(args.runs):
        for name, cmd in COMMANDS:
            for c, code in codes.items():
                times[c, name].append(wall(cmd, code, cwd))
    floor = statistics.median(times["now", COMMANDS[0][0]])
    print(f"{args.runs} fresh processes per command, round robin; {sys.executable}; code {REPO}"
          + (f", baseline {codes['baseline']}" if args.baseline else ""))
    base_cols = f" {'baseline':>8s} {'speed-up':>8s}" if args.baseline else ""
    print(f"{'command':40s} {'median':>7s} {'min':>7s} {'-floor':>7s} {'x floor':>7s}{base_cols} {'goal':>5s}  met"
          "  heavy imports")
    missed = []
    for name, cmd in COMMANDS:
        med, fastest = statistics.median(times["now", name]), min(times["now", name])
        is_floor = name == COMMANDS[0][0]
        met = "-" if is_floor else ("yes" if med <= GOAL_S else "NO")
        if met == "NO":
            missed.append(f"{name} ({med:.3f} s, {med - GOAL_S:+.3f} s)")
        base = ""
        if args.baseline:
            bmed = statistics.median(times["baseline", name])
            base = f" {bmed:8.3f} {bmed / med:7.2f}x"
        heavy = ", ".join(heavy_imports(cmd, REPO, cwd)) or "none"
        print(f"{name:40s} {med:7.3f} {fastest:7.3f} {med - floor:7.3f} {med / floor:7.2f}{base} {GOAL_S:5.1f}  "
              f"{met:3s}  {heavy}")
    print(f"load average after: {load()}")
    if missed:
        print(f"goal missed by: {', '.join(missed)}")
    else:
        print(f"every command's --help within {GOAL_S} s (median)")


if __name__ == "__main__":
    main()
