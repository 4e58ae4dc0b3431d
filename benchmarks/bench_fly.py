"""Flying-swarm figures on this machine: communication per episode by kind beside the paper's
complexity claims, start-up, memory per drone process, and time per period against `dorl
evaluate`. Prints figures; asserts nothing.

    python3 benchmarks/bench_fly.py                  # U = 8, 16, 32, 64; epos and do-rl; T = 8; 1 seed
    python3 benchmarks/bench_fly.py --quick          # CI size: U = 4, 8; T = 2
    python3 benchmarks/bench_fly.py --agents 16 --methods epos --seeds 2 --json

Each run is the real command, `dorl swarm fly ... --json --log-dir D`, in a subprocess:

- communication comes from its report (`communication.per_episode`: what the drones counted, by
  kind; `wire_bytes`: the kernel's TCP counters on the router's port, which carry every kind at
  once, Zenoh's framing, keep-alives and liveliness included, and the world's own link — but on
  one machine not the messages over 3 KB: Zenoh 1.x's default `transport/shared_memory/
  transport_optimization` (threshold 3 072 bytes, for puts, queries and replies) hands them to
  the other process through /dev/shm, so the TCP counters undercount; across machines they
  would cross the wire);
- start-up is the report's `startup_s` (router, world and drones until the tree formed);
- memory is VmRSS (largest sample) and VmHWM (the kernel's peak, last sample) from
  /proc/PID/status of the drone processes, the descendants of that `swarm fly` process whose
  command line is `python -m dorl_runtime.agent --id ... --method ...`, sampled while they run;
- an episode's wall time is the world's, from its log: "episode started" to "episode over" (the
  last period's observation round, one tree iteration, falls after it);
- `dorl evaluate` runs the same method, drones, periods and seeds in a subprocess, for its wall
  time and to check that the metrics are the same.

The paper's table (do-rl-paper.tex, "Comparison of computational and communication costs")
claims communication O(T·I·log U) for EPOS, O(E·T·I·log U) for DO-RL, O(T·I·U) for COHDA and
CBBA, and O(E·T·U²) for MAPPO (E episodes, T periods, I EPOS iterations, U drones). What a tree
run costs is 2·(U−1) messages per iteration in all — under two per drone, whatever U is — while
2·depth ≈ 2·log2 U hops are what one iteration waits for; the tables show both.
MAPPO is not a process swarm here; its cost over the same tree is derived from the measured
observation round (below, `mappo_costs`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dorl_runtime.agent.envelope import Envelope, Kind  # noqa: E402
from dorl_runtime.agent.flight import OBSERVATION, run_number  # noqa: E402
from dorl_runtime.agent.membership import digest  # noqa: E402
from dorl_runtime.config import ScenarioConfig  # noqa: E402
from dorl_runtime.epos import wire  # noqa: E402
from dorl_runtime.epos.messages import Up  # noqa: E402
from dorl_runtime.epos.problem import EposConfig  # noqa: E402
from dorl_runtime.epos.tree import depth_levels  # noqa: E402

KINDS = ("epos", "observation", "world")
SAMPLE_S = 0.5  # memory sampling interval while a swarm flies (VmHWM keeps the peak in between)
DRONE_ENTRY = "dorl_runtime.agent"


# --- the processes of one run -----------------------------------------------------------------


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _status(pid: int) -> dict[str, str]:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    return dict(line.split(":", 1) for line in text.splitlines() if ":" in line)


def _kb_to_mb(value: str | None) -> float | None:
    return int(value.split()[0]) / 1024 if value else None


def is_drone(argv: list[str]) -> bool:
    """`python -m dorl_runtime.agent --id ... --method ...`: a flying drone, not a dataset agent."""
    return any(a == "-m" and b == DRONE_ENTRY for a, b in zip(argv, argv[1:])) and "--id" in argv \
        and "--method" in argv


def children_of(parent: int) -> list[int]:
    """The descendants of `parent`: only this run's processes, never another engineer's swarm.
    Drones forked by the fork server (swarm/forkserver.py) are its children, one level down."""
    ppid: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            p = _status(int(entry.name)).get("PPid", "").strip()
            if p.isdigit():
                ppid[int(entry.name)] = int(p)
    out, frontier = [], {parent}
    while frontier:
        level = [pid for pid, pp in ppid.items() if pp in frontier]
        out += level
        frontier = set(level)
    return out


def pss_mb(pid: int) -> float | None:
    """Proportional set size: shared pages (libraries, Zenoh's shared-memory pool) split among the
    processes that map them, so U drones' PSS add up to what they cost the machine together."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) / 1024
    return None


MEM_FIELDS = ("VmRSS", "VmHWM", "RssAnon", "RssFile", "RssShmem")


@dataclass
class MemorySampler:
    """Per drone process: the largest VmRSS seen, and VmHWM, RssAnon/File/Shmem and PSS as last
    read (VmHWM is the kernel's own peak); the router's and the world's VmHWM."""

    parent: int
    rss: dict[int, float] = field(default_factory=dict)
    last: dict[int, dict[str, float]] = field(default_factory=dict)
    others: dict[str, float] = field(default_factory=dict)

    def sample(self) -> None:
        for pid in children_of(self.parent):
            argv = _cmdline(pid)
            st = _status(pid)
            got = {f: _kb_to_mb(st.get(f)) for f in MEM_FIELDS}
            if any(v is None for v in got.values()):
                continue  # gone between the listing and the read
            if is_drone(argv):
                pss = pss_mb(pid)
                if pss is not None:
                    got["Pss"] = pss
                self.rss[pid] = max(self.rss.get(pid, 0.0), got["VmRSS"])
                self.last[pid] = got
            else:
                role = next((r for r in ("router", "world") if r in argv), None)
                if role:
                    self.others[role] = max(self.others.get(role, 0.0), got["VmHWM"])


# --- one `swarm fly` and one `dorl evaluate` --------------------------------------------------


_WORLD_EVENT = re.compile(r"^(\S+Z) \[info\s*\] (episode started|episode over)\s+episode=(\d+)")


def episode_walls(world_log: str) -> list[float]:
    """Seconds from "episode started" to "episode over" of each episode, by the world's clock."""
    started: dict[int, datetime] = {}
    out = []
    for line in world_log.splitlines():
        m = _WORLD_EVENT.match(line)
        if not m:
            continue
        ts = datetime.fromisoformat(m.group(1).replace("Z", "+00:00"))
        ep = int(m.group(3))
        if m.group(2) == "episode started":
            started[ep] = ts
        elif ep in started:
            out.append((ts - started[ep]).total_seconds())
    return out


def load_average() -> float:
    return os.getloadavg()[0]


@dataclass
class FlyRun:
    agents: int
    method: str
    periods: int
    seeds: int
    report: dict
    wall_s: float
    episode_s: list[float]
    memory: MemorySampler
    load: tuple[float, float]  # 1-minute load average before and after


def fly(agents: int, method: str, periods: int, seeds: int, env: dict | None = None,
        log_dir: str | None = None) -> FlyRun:
    """One `dorl swarm fly` run, sampled for memory while it flies."""
    with tempfile.TemporaryDirectory(prefix="bench-fly-") as tmp:
        logs = log_dir or tmp
        argv = [sys.executable, "-m", "dorl_runtime", "swarm", "fly", "--agents", str(agents), "--method", method,
                "--periods", str(periods), "--seeds", str(seeds), "--json", "--log-dir", logs,
                "--ready-timeout", "600", "--episode-timeout", "1200"]
        load0 = load_average()
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        mem = MemorySampler(proc.pid)
        while True:
            try:
                out, err = proc.communicate(timeout=SAMPLE_S)
                break
            except subprocess.TimeoutExpired:
                mem.sample()
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"swarm fly --agents {agents} --method {method} exited {proc.returncode}: "
                               f"{err.decode(errors='replace')[-2000:]}")
        world_log = Path(logs, "world.log").read_text()
        return FlyRun(agents, method, periods, seeds, json.loads(out), wall, episode_walls(world_log), mem,
                      (load0, load_average()))


def evaluate(agents: int, method: str, periods: int, seeds: int) -> tuple[dict, float]:
    """`dorl evaluate` on the same episodes: its report and its wall time."""
    argv = [sys.executable, "-m", "dorl_runtime", "evaluate", "--method", method, "--drones", str(agents),
            "--periods", str(periods), "--seeds", str(seeds), "--json"]
    t0 = time.perf_counter()
    res = subprocess.run(argv, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"dorl evaluate --method {method} --drones {agents} exited {res.returncode}: "
                           f"{res.stderr[-2000:]}")
    return json.loads(res.stdout), wall


# --- what a drone imports ---------------------------------------------------------------------


_IMPORT = re.compile(r"^import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)")


def import_lines(log_text: str) -> list[tuple[int, str, float]]:
    """`-X importtime` lines as (depth, module, cumulative seconds); depth 0: imported by the
    entry itself (at start-up or, for the lazy imports, when a function first runs)."""
    out = []
    for line in log_text.splitlines():
        m = _IMPORT.match(line)
        if m:
            out.append(((len(m.group(3)) - 1) // 2, m.group(4), int(m.group(2)) / 1e6))
    return out


def import_tops(lines: list[tuple[int, str, float]], top: int = 12) -> tuple[float, list[tuple[str, float]]]:
    """The total and the costliest top-level imports (cumulative seconds)."""
    tops = [(name, sec) for depth, name, sec in lines if depth == 0]
    return sum(sec for _, sec in tops), sorted(tops, key=lambda x: -x[1])[:top]


def drone_imports(method: str) -> tuple[float, list[tuple[str, float]], bool]:
    """What a flying drone imports: a 2-drone, 1-period swarm with PYTHONPROFILEIMPORTTIME set, read
    from drone 0's log. Also: whether torch is among the imports."""
    env = dict(os.environ, PYTHONPROFILEIMPORTTIME="1")
    with tempfile.TemporaryDirectory(prefix="bench-fly-imports-") as logs:
        fly(2, method, 1, 1, env=env, log_dir=logs)
        text = Path(logs, "agent-0.log").read_text()
    lines = import_lines(text)
    total, tops = import_tops(lines)
    return total, tops, any(name.split(".")[0] == "torch" for _, name, _ in lines)


# --- the derived figures ----------------------------------------------------------------------


def tree_depth(agents: int, children: int) -> int:
    return len(depth_levels(agents, children)) - 1


def a2a_message_bytes(agents: int, cells: int) -> int:
    """One drone's one-minute observation as an enveloped EPOS message, what an all-to-all MAPPO
    exchange would send U−1 times per drone per minute: counts and values over N cells, one of
    each non-zero (the cell it sensed), in the same envelope and wire encoding as the tree's."""
    v = np.zeros(2 * cells)
    v[cells // 2] = 1.0
    v[cells + cells // 2] = 7.0  # a typical vehicle count
    run = run_number(0, 0, OBSERVATION)
    body = wire.encode(Up(run=run, epoch=0, iteration=0, sender=agents - 1, subtree_size=1, response=v,
                          dsum=0.0, dsq=0.0))
    return len(Envelope("s" + "0" * 8, Kind.EPOS, str(agents - 1), time.time_ns() // 1000, run, 0,
                        digest(range(agents)), 0, body).encode())


def communication_rows(r: FlyRun, children: int) -> dict:
    """Per episode by kind, and the figures set beside the paper's claims."""
    U, T = r.agents, r.periods
    per = r.report["communication"]["per_episode"]
    wire_total = r.report["communication"].get("wire_bytes", {}).get("total")
    epos_m, obs_m = per["epos"]["messages"], per["observation"]["messages"]
    depth = tree_depth(U, children)
    tree_msgs_per_it = 2 * (U - 1)
    return {
        "by_kind": {k: per[k] for k in KINDS},
        "app_bytes_total": sum(per[k]["app_bytes"] for k in KINDS),
        "wire_bytes": None if wire_total is None else wire_total / r.seeds,
        "depth": depth,
        "log2_U": math.log2(U),
        # no resend shows as a fractional iteration: every iteration of a tree run is 2·(U−1) messages
        "epos_iterations_per_period": epos_m / (tree_msgs_per_it * T) if U > 1 else 0.0,
        "epos_msgs_per_drone_period": epos_m / (U * T),
        "epos_bytes_per_msg": per["epos"]["app_bytes"] / epos_m if epos_m else 0.0,
        "obs_msgs_per_round": obs_m / T,
        "obs_bytes_per_round": per["observation"]["app_bytes"] / T,
    }


def mappo_costs(r: FlyRun, slots: int, cells: int) -> dict:
    """MAPPO needs the others' aggregate every minute: S observation rounds a period instead of
    one, over the same tree. Messages: exactly S× the measured round (a round's count does not
    depend on what it carries). Bytes: S× the measured round is an upper bound, as one minute's
    sums hold about 1/S of the period's non-zero cell-minutes; the estimate pays S envelopes and
    message headers (a2a_message_bytes' size) and the period's payload once. All-to-all: U·(U−1)
    messages a minute, each one drone's one-minute observation."""
    U, T = r.agents, r.periods
    per = r.report["communication"]["per_episode"]["observation"]
    msg = a2a_message_bytes(U, cells)
    return {
        "tree_msgs": slots * per["messages"],
        "tree_bytes_upper": slots * per["app_bytes"],
        "tree_bytes_estimate": slots * per["messages"] * msg + max(0.0, per["app_bytes"] - per["messages"] * msg),
        "a2a_msgs": U * (U - 1) * slots * T,
        "a2a_bytes": U * (U - 1) * slots * T * msg,
        "a2a_msg_bytes": msg,
    }


def memory_row(r: FlyRun) -> dict:
    def mean_max(values: list[float]) -> tuple[float | None, float | None]:
        return (statistics.fmean(values), max(values)) if values else (None, None)

    last = list(r.memory.last.values())
    out = {"drones_seen": len(last), "rss_max_seen": mean_max(list(r.memory.rss.values()))}
    for f in (*MEM_FIELDS, "Pss"):
        out[f] = mean_max([m[f] for m in last if f in m])
    out.update({f"{k}_hwm": v for k, v in r.memory.others.items()})
    return out


def import_rss(steps: tuple[str, ...] = ("numpy", "zenoh", "msgpack", "dorl_runtime.logs",
                                        "dorl_runtime.agent.runtime", "dorl_runtime.agent.drone",
                                        "dorl_runtime.agent.flight", "dorl_runtime.agent.process")) -> list:
    """Resident memory after each import of a drone's, in the order the heavy ones load: where the
    memory of an idle drone goes (before its Zenoh session, runtime threads and plans)."""
    code = (
        "import importlib, json, sys\n"
        "def mem():\n"
        "    st = dict(l.split(':', 1) for l in open('/proc/self/status') if ':' in l)\n"
        "    return [int(st[f].split()[0]) / 1024 for f in ('VmRSS', 'RssAnon', 'RssFile')]\n"
        "out = [['python', *mem()]]\n"
        "for name in sys.argv[1:]:\n"
        "    importlib.import_module(name)\n"
        "    out.append([name, *mem()])\n"
        "print(json.dumps(out))\n"
    )
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", code, *steps], capture_output=True, text=True, env=env, check=True)
    return json.loads(res.stdout)


# --- printing ---------------------------------------------------------------------------------


def _mb(x: float | None) -> str:
    return "—" if x is None else f"{x:.1f}"


def _mm(pair: tuple[float | None, float | None]) -> str:
    return f"{_mb(pair[0])} / {_mb(pair[1])}"


def _ep(x: dict) -> float:
    return statistics.fmean(x["episode_s"]) if x["episode_s"] else float("nan")


def print_communication(records: list[dict]) -> None:
    print("\n1a. communication per episode by kind: messages / application bytes (envelope included); wire: the "
          "kernel's TCP bytes on the router's port, all kinds and the world's link together, without the messages "
          "over 3 KB that Zenoh passed through shared memory")
    print("| U | method | epos | observation | world | app total | wire (TCP) |")
    print("|---|---|---|---|---|---|---|")
    for x in records:
        c, k = x["communication"], x["communication"]["by_kind"]
        cell = lambda n: f"{k[n]['messages']:.0f} / {k[n]['app_bytes']:.0f}"  # noqa: E731
        wire_b = "—" if c["wire_bytes"] is None else f"{c['wire_bytes']:.0f}"
        print(f"| {x['agents']} | {x['method']} | {cell('epos')} | {cell('observation')} | {cell('world')} | "
              f"{c['app_bytes_total']:.0f} | {wire_b} |")
    print("\n1b. EPOS per drone per period against log U; I = epos messages / (2·(U−1)·T), the mean iterations a "
          "period's run took (early stop), exact when nothing was resent")
    print("| U | method | depth | log2 U | epos msgs/drone/period | ÷ log2 U | I | "
          "epos bytes/drone/period | bytes/msg | obs round msgs (2·(U−1)) | obs round bytes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for x in records:
        c, U, T = x["communication"], x["agents"], x["periods"]
        it, per_drone = c["epos_iterations_per_period"], c["epos_msgs_per_drone_period"]
        epos = c["by_kind"]["epos"]
        print(f"| {U} | {x['method']} | {c['depth']} | {c['log2_U']:.0f} | {per_drone:.2f} | "
              f"{per_drone / c['log2_U']:.2f} | {it:.2f} | "
              f"{epos['app_bytes'] / (U * T):.0f} | {c['epos_bytes_per_msg']:.0f} | "
              f"{c['obs_msgs_per_round']:.0f} ({2 * (U - 1)}) | {c['obs_bytes_per_round']:.0f} |")
    print("\n1c. MAPPO's per-minute aggregated observation per episode, from the measured round: S rounds a period "
          "over the same tree, or all-to-all (U·(U−1) messages a minute); beside what DO-RL sent "
          "(epos + observation)")
    print("| U | from | tree msgs | tree bytes: S× round (upper) | estimate | all-to-all msgs | "
          "all-to-all bytes | measured msgs / bytes (epos + observation) | fewer msgs than tree / all-to-all |")
    print("|---|---|---|---|---|---|---|---|---|")
    for x in records:
        if x["method"] != "do-rl" and any(y["method"] == "do-rl" and y["agents"] == x["agents"] for y in records):
            continue
        m, k = x["mappo"], x["communication"]["by_kind"]
        sent = k["epos"]["messages"] + k["observation"]["messages"]
        print(f"| {x['agents']} | {x['method']} | {m['tree_msgs']:.0f} | {m['tree_bytes_upper']:.0f} | "
              f"{m['tree_bytes_estimate']:.0f} | {m['a2a_msgs']:.0f} | "
              f"{m['a2a_bytes']:.0f} ({m['a2a_msg_bytes']} B each) | "
              f"{sent:.0f} / {k['epos']['app_bytes'] + k['observation']['app_bytes']:.0f} | "
              f"{100 * (1 - sent / m['tree_msgs']):.1f} % / {100 * (1 - sent / m['a2a_msgs']):.1f} % |")


def print_processes(records: list[dict]) -> None:
    print("\n2. start-up (report's startup_s: router, world and drones until the tree formed)")
    print("| U | method | startup_s | load before → after |")
    print("|---|---|---|---|")
    for x in records:
        print(f"| {x['agents']} | {x['method']} | {x['startup_s']:.1f} | {x['load'][0]:.1f} → {x['load'][1]:.1f} |")
    print("\n3. memory per drone process, MB, mean / max over the drones (VmRSS: largest sample; the rest: last "
          "sample while flying; PSS splits shared pages among the processes mapping them)")
    print("| U | method | drones | VmRSS | VmHWM | RssAnon | RssFile | RssShmem | PSS | router, world VmHWM |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for x in records:
        m = x["memory"]
        print(f"| {x['agents']} | {x['method']} | {m['drones_seen']} | {_mm(m['rss_max_seen'])} | {_mm(m['VmHWM'])} | "
              f"{_mm(m['RssAnon'])} | {_mm(m['RssFile'])} | {_mm(m['RssShmem'])} | {_mm(m['Pss'])} | "
              f"{_mb(m.get('router_hwm'))}, {_mb(m.get('world_hwm'))} |")
    print("\n4. time per period (the world's episode wall time / T) and `swarm fly` against `dorl evaluate` "
          "(whole commands, same method, drones, periods, seeds)")
    print("| U | method | episode s | s/period | fly wall s | evaluate wall s | fly ÷ evaluate | "
          "episodes ÷ evaluate | same metrics | timeouts |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for x in records:
        ep = _ep(x)
        print(f"| {x['agents']} | {x['method']} | {ep:.2f} | {ep / x['periods']:.3f} | {x['fly_wall_s']:.1f} | "
              f"{x['evaluate_wall_s']:.1f} | {x['fly_wall_s'] / x['evaluate_wall_s']:.1f}× | "
              f"{ep * x['seeds'] / x['evaluate_wall_s']:.2f}× | {x['same_metrics']} | {x['timeouts'] or '—'} |")


def print_imports(imports: dict) -> None:
    print(f"\nwhat a flying drone imports (-X importtime of drone 0 in a 2-drone {imports['method']} swarm): "
          f"{imports['total_s']:.2f} s in all; torch imported: {imports['torch']}; costliest top-level imports:")
    for name, sec in imports["top"]:
        print(f"  {sec:6.3f} s  {name}")
    print("resident memory after each import (VmRSS / RssAnon / RssFile MB, one fresh python):")
    prev = 0.0
    for name, rss, anon, fil in imports["rss_steps"]:
        print(f"  {rss:6.1f} / {anon:5.1f} / {fil:5.1f}  (+{rss - prev:5.1f})  {name}")
        prev = rss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, action="append", help="Swarm sizes U (default 8, 16, 32, 64).")
    ap.add_argument("--methods", nargs="+", default=["epos", "do-rl"], choices=["epos", "do-rl", "greedy"])
    ap.add_argument("--periods", type=int, default=8, help="Periods T per episode (default 8).")
    ap.add_argument("--seeds", type=int, default=1, help="Episodes per run, seeds 0..K-1 (default 1).")
    ap.add_argument("--quick", action="store_true", help="CI size: U = 4, 8 and T = 2.")
    ap.add_argument("--no-imports", action="store_true", help="Skip the drone's -X importtime run.")
    ap.add_argument("--json", action="store_true", help="Also print every record as one JSON object.")
    args = ap.parse_args()
    sizes = args.agents or ([4, 8] if args.quick else [8, 16, 32, 64])
    periods = 2 if args.quick else args.periods
    cfg = ScenarioConfig()
    cells, slots, children = cfg.grid.cells, cfg.timeslots, EposConfig().children
    print(f"flying-swarm benchmark: {os.cpu_count()} CPUs, load {load_average():.1f}; U = {sizes}, "
          f"methods {args.methods}, T = {periods}, {args.seeds} seed(s); N = {cells} cells, S = {slots} minutes; "
          f"router, world and drones on loopback")
    records = []
    for U in sizes:
        for method in args.methods:
            r = fly(U, method, periods, args.seeds)
            ev, ev_wall = evaluate(U, method, periods, args.seeds)
            rec = {
                "agents": U, "method": method, "periods": periods, "seeds": args.seeds,
                "startup_s": r.report["startup_s"], "fly_wall_s": r.wall_s, "episode_s": r.episode_s,
                "evaluate_wall_s": ev_wall, "same_metrics": ev["metrics"] == r.report["metrics"],
                "timeouts": r.report["timeouts"], "load": r.load,
                "communication": communication_rows(r, children), "mappo": mappo_costs(r, slots, cells),
                "memory": memory_row(r),
            }
            records.append(rec)
            ep = statistics.fmean(r.episode_s) if r.episode_s else float("nan")
            print(f"  U={U} {method}: up {rec['startup_s']:.1f} s, episode {ep:.2f} s, fly {r.wall_s:.1f} s, "
                  f"evaluate {ev_wall:.1f} s, same metrics {rec['same_metrics']}, timeouts {r.report['timeouts']}, "
                  f"load {r.load[0]:.1f}→{r.load[1]:.1f}", flush=True)
    imports = None
    if not args.no_imports:
        method = "do-rl" if "do-rl" in args.methods else args.methods[0]
        total, tops, torch = drone_imports(method)
        imports = {"method": method, "total_s": total, "top": tops, "torch": torch, "rss_steps": import_rss()}
    print_communication(records)
    print_processes(records)
    if imports:
        print_imports(imports)
    if args.json:
        print(json.dumps({"records": records, "imports": imports}, indent=2))


if __name__ == "__main__":
    main()
