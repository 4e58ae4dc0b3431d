"""Swarm start-up with and without the fork server (swarm/forkserver.py). Prints figures; asserts nothing.

    python3 benchmarks/bench_startup.py                      # N = 16, 64; epos; fork server on and off
    python3 benchmarks/bench_startup.py --agents 16 --repeat 3 --json
    python3 benchmarks/bench_startup.py --command up         # `dorl swarm up` on a synthetic dataset

Each run is the real command, `dorl swarm fly --agents N --method epos --periods 1 --seeds 1
--json --log-dir D`, in a subprocess, with DORL_FORKSERVER=1 (agents forked by the fork server)
or DORL_FORKSERVER=0 (every agent fork + exec, as before). The modes alternate run by run, so a
burst of other work on the machine falls on both. Per run:

- `startup_s`: the report's (drones spawned → tree formed and the world serving);
- `formed_s`: from the command's launch to the world's "episode started" (its log's UTC
  timestamp): the swarm formed and running, the orchestrator's own imports, the router, the fork
  server, the world and every drone included; `drones_up_s`: launch → the last drone's "drone up";
- `cpu_s`: user + system CPU of the whole command and every process under it (its episode
  too): RUSAGE_CHILDREN, which counts a forked agent through the fork server that reaped it;
- `forked`: drones that came from the fork server (the server logs one line per fork);
- the phases, each from the launch: `router_up_s` (its "router up"), `server_ready_s` (the fork
  server's "ready"), `world_up_s` (the world's "world up");
- the load average (1 min) before and after.

With `--command up` each run is `dorl swarm up --dataset DS --iterations 4 --runs 1 --json
--log-dir D` (a synthetic dataset, N agents, 6 plans of 32 values): no world, so `drones_up_s`
is launch → the last "agent up", and the command's wall time (formed, one 4-iteration run,
stopped) bounds the formation from above; it reports no `startup_s` and no `formed_s`.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _stamp(line: str) -> float | None:
    """The UTC time of a structlog console line (`2026-12-21T12:05:27.618219Z [info ...`)."""
    head = line.split(" ", 1)[0]
    if not head.endswith("Z"):
        return None
    try:
        return datetime.fromisoformat(head[:-1] + "+00:00").timestamp()
    except ValueError:
        return None


def _first(path: Path, marker: str) -> float | None:
    try:
        for line in path.read_text(errors="replace").splitlines():
            if marker in line:
                return _stamp(line)
    except OSError:
        pass
    return None


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(agents: int, fork: bool, timeout: float, command: str = "fly", dataset: Path | None = None) -> dict:
    env = dict(os.environ, DORL_FORKSERVER="1" if fork else "0")
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as logs:
        if command == "up":
            argv = [sys.executable, "-m", "dorl_runtime", "swarm", "up", "--dataset", str(dataset),
                    "--iterations", "4", "--runs", "1", "--json", "--log-dir", logs]
        else:
            argv = [sys.executable, "-m", "dorl_runtime", "swarm", "fly", "--agents", str(agents), "--method", "epos",
                    "--periods", "1", "--seeds", "1", "--json", "--log-dir", logs]
        load0 = os.getloadavg()[0]
        cpu0 = _children_cpu()
        launched = time.time()
        t0 = time.monotonic()
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
        wall = time.monotonic() - t0
        cpu = _children_cpu() - cpu0
        load1 = os.getloadavg()[0]
        if proc.returncode != 0:
            raise SystemExit(f"swarm fly exited {proc.returncode}:\n{proc.stderr[-3000:]}")
        report = json.loads(proc.stdout)
        d = Path(logs)
        episode = _first(d / "world.log", "episode started")
        ups = [_first(d / f"agent-{a}.log", "agent up" if command == "up" else "drone up") for a in range(agents)]
        server_log = d / "forkserver.log"
        forked = server_log.read_text().count("forked ") if server_log.exists() else 0
        phases = {key: (None if t is None else t - launched) for key, t in (
            ("router_up_s", _first(d / "router.log", "router up")), ("server_ready_s", _first(server_log, "ready:")),
            ("world_up_s", _first(d / "world.log", "world up")))}
    return {
        "command": command, "agents": agents, "forkserver": fork, "startup_s": report.get("startup_s"),
        "formed_s": None if episode is None else episode - launched,
        "drones_up_s": None if None in ups else max(ups) - launched,
        "wall_s": wall, "cpu_s": cpu, "forked": forked, "load": [load0, load1], **phases,
    }


def _dataset(folder: Path, agents: int) -> Path:
    from dorl_runtime.swarm.synthetic import write_synthetic_dataset

    return Path(write_synthetic_dataset(folder / f"ds{agents}", agents=agents, plans=6, dim=32))


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, action="append", help="swarm sizes (default 16 and 64)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per size and mode (default 1)")
    ap.add_argument("--timeout", type=float, default=600.0, help="bound on one command (s)")
    ap.add_argument("--json", action="store_true", help="print every run as JSON too")
    ap.add_argument("--command", choices=("fly", "up"), default="fly", help="swarm fly (default) or swarm up")
    args = ap.parse_args()
    sizes = args.agents or [16, 64]
    scratch = tempfile.TemporaryDirectory(prefix="bench-startup-ds-")
    datasets = {n: _dataset(Path(scratch.name), n) for n in sizes} if args.command == "up" else {}
    print(f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f} at the start; "
          f"{datetime.now().astimezone().isoformat(timespec='seconds')}")
    runs = []
    for n in sizes:
        for k in range(args.repeat):
            for fork in ((True, False) if k % 2 == 0 else (False, True)):
                r = run_once(n, fork, args.timeout, args.command, datasets.get(n))
                runs.append(r)
                print(f"  {args.command} N={n} fork server {'on ' if fork else 'off'}: formed {_fmt(r['formed_s'])} s "
                      f"after launch (startup_s {_fmt(r['startup_s'])}, drones up {_fmt(r['drones_up_s'])}), "
                      f"wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, forked {r['forked']}; router up "
                      f"{_fmt(r['router_up_s'])}, server ready {_fmt(r['server_ready_s'])}, world up "
                      f"{_fmt(r['world_up_s'])}; "
                      f"load {r['load'][0]:.1f} → {r['load'][1]:.1f}", flush=True)
    print(f"\n`swarm {args.command}`:\n")
    print("| N | fork server | launch → formed s | startup_s | launch → drones up s | command s | CPU s | load |")
    print("|---|---|---|---|---|---|---|---|")
    for n in sizes:
        for fork in (True, False):
            rs = [r for r in runs if r["agents"] == n and r["forkserver"] == fork]
            med = {key: (statistics.median(vals) if (vals := [r[key] for r in rs if r[key] is not None]) else None)
                   for key in ("formed_s", "startup_s", "drones_up_s", "wall_s", "cpu_s")}
            loads = [x for r in rs for x in r["load"]]
            print(f"| {n} | {'on' if fork else 'off'} | {_fmt(med['formed_s'])} | {_fmt(med['startup_s'])} | "
                  f"{_fmt(med['drones_up_s'])} | {med['wall_s']:.1f} | {med['cpu_s']:.1f} | "
                  f"{min(loads):.1f}–{max(loads):.1f} |")
    if args.repeat > 1:
        print(f"(medians of {args.repeat} runs each)")
    if args.json:
        print(json.dumps(runs, indent=1))
    scratch.cleanup()


if __name__ == "__main__":
    main()
