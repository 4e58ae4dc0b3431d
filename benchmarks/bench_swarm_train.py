"""Training over the swarm against training in process, and where the swarm's time goes.

Prints figures; asserts nothing.

    python3 benchmarks/bench_swarm_train.py               # 8 drones, 4 periods, 16 episodes, envs 8
    python3 benchmarks/bench_swarm_train.py --quick       # CI size: 4 drones, 2 periods, 4 episodes, envs 2
    python3 benchmarks/bench_swarm_train.py --json        # also every record as one JSON object
    python3 benchmarks/bench_swarm_train.py --baseline DIR   # the same runs with another dorl_runtime too
    python3 benchmarks/bench_swarm_train.py --code DIR --repeat 3   # measure a frozen copy, 3 runs each

One run of the script runs, on the same scenario, seed and learner settings (learner.envs, one
epoch, no evaluation during training: `learner.eval_interval=0`, so neither side spends its
time flying the eval split), the real commands in subprocesses:

- `dorl train --json` (the worlds in worker processes): its episodes/s and `timings_s`;
- `dorl swarm train --sync --json --log-dir D` and `--async`: router, world, learner and one
  process per drone on loopback.

Where the swarm's figures come from (this script times only the whole command and samples CPU):

- episodes/s, start-up (`startup_s`: world and learner spawned → the tree formed and the world
  serving) and the time from a new weights version to the last drone installing it
  (`weights_latency`, both reports timed by the orchestrator) are the report's;
- the drones' seconds per episode by phase are the report's `drone_timing` (each drone's
  `flown` report carries `timing`, agent/flight.py and agent/learning.py): decide (observation
  + policy), plans (generation), epos (the selection run: compute, messages and the wait for
  the slowest drone of the tree), sense (the world query), observation (the observation round),
  land, transition (encode + put), weights (open, check, install), between (this drone idle
  from its last episode's end to the next start: what a sync drone waits for weights), cpu
  (the drone process's CPU over the episode, Zenoh's threads included);
- the learner's seconds per update are its log's `update` lines (learner.log): assemble
  (taking transitions in, on its loop, since the last update), replay (the rollout rebuilt
  through the torch networks), ppo, record (train.csv, TensorBoard), eval (none here),
  checkpoint (every update, before its weights go out), encode (the weights message), publish
  (the put);
- each episode's wall time at the world, and the gap to the next episode's start, from the
  world's log ("episode started" / "episode over"; the last period's observation round falls
  after "over");
- CPU seconds by process role (drones, world, learner, router), read from /proc/PID/stat of
  the command's children every SAMPLE_S while it runs: during training (between the samples
  before the first episode started and before the last one ended, per episode) and in all;
  the orchestrator's is the rest of the command's (RUSAGE_CHILDREN, counted once it exited).

Every command runs from a neutral folder with PYTHONPATH naming the code it measures (this
checkout, or with `--baseline DIR` a folder holding another `dorl_runtime`, e.g. `git archive
HEAD dorl_runtime | tar -x -C DIR`), so neither the current folder nor the editable install
decides; the children inherit both. With a baseline each run is made with both codes, one
right after the other, so a change is measured before and after on about the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_fly import _cmdline, children_of, is_drone  # noqa: E402

SAMPLE_S = 0.25
CLK_TCK = os.sysconf("SC_CLK_TCK")
DRONE_PHASES = ("decide", "plans", "epos", "sense", "observation", "land", "transition", "weights")
LEARNER_STEPS = ("assemble_s", "replay_s", "ppo_s", "record_s", "eval_s", "checkpoint_s", "encode_s", "publish_s")
ROLES = ("drones", "world", "learner", "router")


def load() -> float:
    return os.getloadavg()[0]


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def role_of(argv: list[str]) -> str | None:
    if is_drone(argv):
        return "drones"
    return next((r for r in ("router", "world", "learner") if r in argv[:4]), None)


def cpu_seconds(pid: int) -> float | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


@dataclass
class CpuSampler:
    """CPU seconds of each child of `parent` by role, sampled over time: (unix time, {role: s})."""

    parent: int
    last: dict[int, tuple[str, float]] = field(default_factory=dict)
    series: list[tuple[float, dict[str, float]]] = field(default_factory=list)

    def sample(self) -> None:
        for pid in children_of(self.parent):
            role = role_of(_cmdline(pid))
            s = cpu_seconds(pid) if role else None
            if s is not None:
                self.last[pid] = (role, s)
        by_role = {r: 0.0 for r in ROLES}
        for role, s in self.last.values():
            by_role[role] += s
        self.series.append((time.time(), by_role))

    def at(self, when: float) -> dict[str, float]:
        """The last sample taken before `when` (unix time); zeros before the first."""
        before = [s for t, s in self.series if t <= when]
        return before[-1] if before else {r: 0.0 for r in ROLES}


def run_command(argv: list[str], code: Path, sample: bool) -> tuple[dict, float, float, CpuSampler | None]:
    """The command's JSON report, its wall seconds, its CPU seconds (all its processes) and, with
    `sample`, its children's CPU over time; run from a neutral folder on the dorl_runtime in `code`."""
    env = dict(os.environ, PYTHONPATH=str(code))
    cpu0, t0 = children_cpu(), time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-strain-cwd-") as cwd:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=cwd)
        return _finish(proc, argv, cpu0, t0, sample)


def _finish(proc: subprocess.Popen, argv: list[str], cpu0: float, t0: float, sample: bool):
    cpu = CpuSampler(proc.pid) if sample else None
    try:
        while True:
            try:
                out, err = proc.communicate(timeout=SAMPLE_S)
                break
            except subprocess.TimeoutExpired:
                if cpu is not None:
                    cpu.sample()
    except BaseException:  # Ctrl-C or a failed sample: the command (it stops its swarm on SIGTERM) goes too
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        raise
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv[2:6])} exited {proc.returncode}: {err.decode(errors='replace')[-2000:]}")
    return json.loads(out), wall, children_cpu() - cpu0, cpu


# --- the logs ---------------------------------------------------------------------------------


_TS = r"^(\S+Z) \[\w+\s*\] "
_WORLD = re.compile(_TS + r"(episode started|episode over)\s+episode=(\d+)")
_UPDATE = re.compile(_TS + r"update\s")
_NUM = re.compile(r"(\w+)=(-?[\d.]+(?:e-?\d+)?)(?=\s|$)")


def _ts(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def world_episodes(text: str) -> dict[int, list[float]]:
    """Episode → [started, over] (unix time) from the world's log."""
    out: dict[int, list[float]] = {}
    for line in text.splitlines():
        m = _WORLD.match(line)
        if m:
            out.setdefault(int(m.group(3)), [None, None])[m.group(2) == "episode over"] = _ts(m.group(1))
    return {e: v for e, v in out.items() if None not in v}


def learner_updates(text: str) -> list[dict[str, float]]:
    """The numeric fields of every `update` line of the learner's log."""
    out = []
    for line in text.splitlines():
        if _UPDATE.match(line):
            out.append({k: float(v) for k, v in _NUM.findall(line)})
    return out


# --- the runs ---------------------------------------------------------------------------------


def learner_sets(envs: int) -> list[str]:
    return ["--set", f"learner.envs={envs}", "--set", "learner.epochs=1", "--set", "learner.eval_interval=0"]


def train_in_process(args, code: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-strain-") as tmp:
        argv = [sys.executable, "-m", "dorl_runtime", "train", "--drones", str(args.agents), "--periods",
                str(args.periods), "--episodes", str(args.episodes), "--seed", str(args.seed),
                *learner_sets(args.envs), "--out", str(Path(tmp, "run")), "--json", "--no-progress"]
        l0 = load()
        rep, wall, cpu, _ = run_command(argv, code, sample=False)
    return {"mode": "in process", "episodes": rep["episodes"], "wall_s": rep["wall_s"],
            "episodes_per_s": rep["episodes_per_s"], "startup_s": wall - rep["wall_s"], "command_s": wall,
            "cpu_s": cpu, "timings_s": rep.get("timings_s", {}), "load": (l0, load())}


def train_swarm(args, mode: str, code: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-strain-") as tmp:
        logs = Path(tmp, "logs")
        logs.mkdir()
        argv = [sys.executable, "-m", "dorl_runtime", "swarm", "train", "--agents", str(args.agents),
                "--periods", str(args.periods), "--episodes", str(args.episodes), "--seed", str(args.seed),
                f"--{mode}", *learner_sets(args.envs), "--out", str(Path(tmp, "run")), "--json",
                "--log-dir", str(logs), "--ready-timeout", "120"]
        l0 = load()
        try:
            rep, wall, cpu_all, cpu = run_command(argv, code, sample=True)
        except RuntimeError as err:  # what the children said goes with it: their logs go with tmp
            tails = {f.name: f.read_text(errors="replace").splitlines()[-5:] for f in sorted(logs.glob("*.log"))
                     if not f.name.startswith("agent-")}
            raise RuntimeError(f"{err}\n" + "\n".join(f"{n}: {line}" for n, ls in tails.items() for line in ls)) from None
        world = world_episodes(Path(logs, "world.log").read_text())
        updates = learner_updates(Path(logs, "learner.log").read_text())
    eps = sorted(world)
    walls = [world[e][1] - world[e][0] for e in eps]
    gaps = [world[b][0] - world[a][1] for a, b in zip(eps, eps[1:])]
    # CPU while training: the samples before the first episode started and before the last one
    # ended (the shutdown, a learner's torch teardown among it, is not training)
    zero = {r: 0.0 for r in ROLES}
    start, stop = (cpu.at(world[eps[0]][0]), cpu.at(world[eps[-1]][1])) if eps else (zero, zero)
    window = [t for t, _ in cpu.series if t <= world[eps[-1]][1]] if eps else []
    spanned = (window[-1] - max(t for t, _ in cpu.series if t <= world[eps[0]][0])) if len(window) > 1 else 0.0
    flown = rep["episodes_flown"]
    per_s = len(eps) / (world[eps[-1]][1] - world[eps[0]][0]) if len(eps) > 1 else 0.0
    cpu_train = {r: (stop[r] - start[r]) / (spanned * per_s) if spanned and per_s else None for r in ROLES}
    end = cpu.series[-1][1] if cpu.series else zero
    cpu_total = {r: end[r] for r in ROLES}
    cpu_total["orchestrator"] = max(0.0, cpu_all - sum(end.values()))
    steps = {k: sum(u.get(k, 0.0) for u in updates) for k in (*LEARNER_STEPS, "seconds")}
    return {
        "mode": f"swarm {mode}", "episodes": rep["episodes"], "episodes_flown": flown, "updates": rep["updates"],
        "wall_s": rep["wall_s"], "episodes_per_s": rep["episodes_per_s"], "startup_s": rep["startup_s"],
        "command_s": wall, "cpu_s": cpu_all, "load": (l0, load()),
        "episode_wall_s": statistics.fmean(walls) if walls else None,
        "gap_s": gaps, "weights_latency": rep.get("weights_latency"), "drone_timing": rep.get("drone_timing"),
        "learner_steps_s": steps, "learner_updates": len(updates), "cpu_per_episode_s": cpu_train,
        "cpu_total_s": cpu_total, "learner_counts": rep.get("learner"), "timeouts": rep.get("timeouts"),
        "transitions": {k: rep["transitions"][k] for k in ("sent", "received", "lost")},
    }


# --- printing ---------------------------------------------------------------------------------


def _f(x, digits=3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def print_throughput(records: list[dict]) -> None:
    print("\n1. throughput (training wall: the command's own `wall_s`; start-up: in process, the command's wall "
          "less its training; swarm, the report's startup_s)")
    print("| code | run | episodes (flown) | updates | training s | episodes/s | start-up s | command s | "
          "CPU s (all processes) | load before → after |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in records:
        flown = f" ({r['episodes_flown']})" if "episodes_flown" in r else ""
        print(f"| {r['code']} | {r['mode']} | {r['episodes']}{flown} | {r.get('updates', '—')} | {r['wall_s']:.2f} | "
              f"{r['episodes_per_s']:.2f} | {r['startup_s']:.1f} | {r['command_s']:.1f} | {r['cpu_s']:.1f} | "
              f"{r['load'][0]:.1f} → {r['load'][1]:.1f} |")


def print_breakdown(records: list[dict], batch: int) -> None:
    swarm = [r for r in records if r["mode"].startswith("swarm")]
    if not swarm:
        return
    print("\n2. a swarm episode's wall time, seconds per episode: the training wall ÷ episodes flown, the world's "
          "episode (started → over) and the gaps between episodes (after the last episode of a batch: the update "
          f"and its weights; batch = {batch})")
    print("| code | run | wall / episode | world episode | gap, within a batch (mean) | gap, after a batch (mean) |")
    print("|---|---|---|---|---|---|")
    for r in swarm:
        gaps = r["gap_s"]
        after = [g for i, g in enumerate(gaps) if (i + 1) % batch == 0]
        within = [g for i, g in enumerate(gaps) if (i + 1) % batch != 0]
        per = r["wall_s"] / r["episodes_flown"]
        print(f"| {r['code']} | {r['mode']} | {per:.3f} | {_f(r['episode_wall_s'])} | "
              f"{_f(statistics.fmean(within) if within else None)} | {_f(statistics.fmean(after) if after else None)} |")
    timed = [r for r in swarm if r.get("drone_timing") and r["drone_timing"].get("mean_s")]
    if timed:
        print("\n3. a drone's episode by phase, seconds per drone per episode: mean over drones (slowest drone); "
              "other = episode − phases (the loop's scheduling); between = idle before the episode; cpu = the "
              "drone process's CPU")
        cols = (*DRONE_PHASES, "other", "episode", "between", "cpu")
        print("| code | run | " + " | ".join(cols) + " |")
        print("|---|---|" + "---|" * len(cols))
        for r in timed:
            m, s = r["drone_timing"]["mean_s"], r["drone_timing"]["slowest_s"]
            cells = []
            for k in cols:
                if k == "other":
                    cells.append(_f(m.get("episode", 0) - sum(m.get(p, 0) for p in DRONE_PHASES)))
                else:
                    cells.append(f"{_f(m.get(k))} ({_f(s.get(k))})")
            print(f"| {r['code']} | {r['mode']} | " + " | ".join(cells) + " |")
    print("\n4. the learner, seconds per episode learned (its log's update lines, summed ÷ episodes); weights: "
          "first report of a version → last drone's install report (report's weights_latency)")
    print("| code | run | updates | " + " | ".join(k[:-2] for k in LEARNER_STEPS) +
          " | update total | weights latency mean / max s |")
    print("|---|---|---|" + "---|" * (len(LEARNER_STEPS) + 2))
    for r in swarm:
        st, n = r["learner_steps_s"], max(1, r["episodes"])
        wl = r.get("weights_latency") or {}
        print(f"| {r['code']} | {r['mode']} | {r['learner_updates']} | " +
              " | ".join(_f(st[k] / n, 4) for k in LEARNER_STEPS) +
              f" | {_f(st['seconds'] / n, 4)} | {_f(wl.get('mean_s'))} / {_f(wl.get('max_s'))} |")
    print("\n5. CPU seconds per episode by process while training (all drones together), and the 2-core floor "
          "(sum ÷ 2): the episode cannot be faster than that on this machine")
    print("| code | run | " + " | ".join(ROLES) + " | sum | ÷ 2 cores | CPU in all: orchestrator, learner |")
    print("|---|---|" + "---|" * (len(ROLES) + 3))
    for r in swarm:
        c = r["cpu_per_episode_s"]
        if None in c.values():
            continue
        tot = sum(c.values())
        print(f"| {r['code']} | {r['mode']} | " + " | ".join(_f(c[k]) for k in ROLES) +
              f" | {tot:.3f} | {tot / 2:.3f} | {r['cpu_total_s']['orchestrator']:.1f}, "
              f"{r['cpu_total_s']['learner']:.1f} |")
    inproc = [r for r in records if r["mode"] == "in process"]
    if inproc:
        print("\n6. `dorl train`'s own timings, seconds per episode")
        for r in inproc:
            n = max(1, r["episodes"])
            print(f"  {r['code']}: " + ", ".join(f"{k} {v / n:.4f}" for k, v in sorted(r["timings_s"].items())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=8, help="Drones U (default 8).")
    ap.add_argument("--periods", type=int, default=4, help="Periods T per episode (default 4).")
    ap.add_argument("--episodes", type=int, default=16, help="Training episodes E (default 16).")
    ap.add_argument("--envs", type=int, default=8, help="Episodes per update, learner.envs (default 8).")
    ap.add_argument("--seed", type=int, default=0, help="Learner seed S of every run (default 0).")
    ap.add_argument("--modes", nargs="+", default=["in-process", "sync", "async"],
                    choices=["in-process", "sync", "async"])
    ap.add_argument("--code", metavar="DIR", help="The dorl_runtime measured as `this` (default: this checkout).")
    ap.add_argument("--baseline", metavar="DIR", help="Also run every command with PYTHONPATH=DIR (another "
                    "dorl_runtime), right after this code's.")
    ap.add_argument("--repeat", type=int, default=1, help="Runs of each command (per code), interleaved (default 1).")
    ap.add_argument("--quick", action="store_true", help="CI size: 4 drones, 2 periods, 4 episodes, envs 2.")
    ap.add_argument("--json", action="store_true", help="Also print every record as one JSON object.")
    args = ap.parse_args()
    if args.quick:
        args.agents, args.periods, args.episodes, args.envs = 4, 2, 4, 2
    codes = [("this", Path(args.code).resolve() if args.code else REPO)]
    if not (codes[0][1] / "dorl_runtime" / "__init__.py").exists():
        ap.error(f"--code {codes[0][1]}: no dorl_runtime/ there")
    if args.baseline:
        base = Path(args.baseline).resolve()
        if not (base / "dorl_runtime" / "__init__.py").exists():
            ap.error(f"--baseline {base}: no dorl_runtime/ there")
        codes.append(("baseline", base))
    print(f"swarm training benchmark: {os.cpu_count()} CPUs, load {load():.1f}; U = {args.agents}, T = "
          f"{args.periods}, E = {args.episodes}, envs {args.envs}, 1 epoch, no evaluation; dense testbed")
    records = []
    for _, mode in [(k, m) for k in range(args.repeat) for m in args.modes]:  # modes interleaved too
        for name, code in codes:  # interleaved: both codes see about the same load
            r = train_in_process(args, code) if mode == "in-process" else train_swarm(args, mode, code)
            r["code"] = name
            records.append(r)
            print(f"  {name} {r['mode']}: {r['episodes_per_s']:.2f} episodes/s, training {r['wall_s']:.1f} s, "
                  f"start-up {r['startup_s']:.1f} s, load {r['load'][0]:.1f}→{r['load'][1]:.1f}", flush=True)
    print_throughput(records)
    print_breakdown(records, args.envs)
    if args.baseline:
        print("\n7. this code against the baseline, medians over the runs: episodes/s (this ÷ baseline) and "
              "start-up s (baseline ÷ this)")
        for mode in {r["mode"]: None for r in records}:
            this = [r for r in records if r["mode"] == mode and r["code"] == "this"]
            base = [r for r in records if r["mode"] == mode and r["code"] == "baseline"]
            if this and base:
                med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
                print(f"  {mode}: episodes/s {med(this, 'episodes_per_s'):.2f} vs {med(base, 'episodes_per_s'):.2f} "
                      f"({med(this, 'episodes_per_s') / med(base, 'episodes_per_s'):.2f}×); start-up "
                      f"{med(this, 'startup_s'):.1f} vs {med(base, 'startup_s'):.1f} s "
                      f"({med(base, 'startup_s') / med(this, 'startup_s'):.2f}×); command "
                      f"{med(this, 'command_s'):.1f} vs {med(base, 'command_s'):.1f} s")
    if args.json:
        print(json.dumps({"records": records}, indent=2))


if __name__ == "__main__":
    main()
