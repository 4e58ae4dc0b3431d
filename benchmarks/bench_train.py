"""DO-RL training throughput on the basic scenario (16 drones, 8 periods, dense testbed, EPOS),
and where the time goes.

Target (issue 11): 5 000 episodes in ≤ 8 minutes on the 2-core machine (issue 5's was 10). Two
measurements:
  1. breakdown: a short run with the worlds in the training process, so every second is
     attributed — plan generation/execution, EPOS selection, observations, policy forward,
     PPO update, evaluation, checkpoints;
  2. throughput: the default configuration (2 worker processes) over --episodes episodes,
     extrapolated to 5 000 (or measured, with --episodes 5000).
The machine's load average is printed too: on a shared machine the numbers scale with it, and
so is the CPU the rest of the machine used meanwhile (all busy CPU from /proc/stat less ours).

    python benchmarks/bench_train.py [--episodes 200] [--breakdown-episodes 48] [--selector auto]
    python benchmarks/bench_train.py --compare /tmp/old-checkout --pairs 3 --episodes 300

--compare alternates the throughput run of another checkout (e.g. `git worktree add /tmp/old
HEAD`) with this one's, in fresh processes, `--pairs` times, and prints each run's figures and
the ratio of each pair: the way to measure a change on a machine whose load moves.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from checkout_ab import run_json, versions  # benchmarks/, beside this script

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.methods import do_rl

TARGET_EPISODES, TARGET_S = 5000, 480.0


def machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy (user, nice, system, irq, softirq, steal)."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return float("nan")
    return sum(int(fields[i]) for i in (0, 1, 2, 5, 6, 7)) / os.sysconf("SC_CLK_TCK")


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cfg: ScenarioConfig, learner: LearnerConfig, values, selector: str) -> tuple[float, dict, dict]:
    """Train; (wall s, trainer timings, env timings + CPU seconds of this process and of the
    workers). CPU time is what a shared, overloaded machine cannot inflate much."""
    with tempfile.TemporaryDirectory() as out:
        trainer = do_rl.build_trainer(cfg, learner, values, out, selector=selector, tensorboard=False)
        c0, k0 = time.process_time(), children_cpu()
        try:
            t = time.perf_counter()
            trainer.train()
            wall = time.perf_counter() - t
            env_t = trainer.env.timings()
        finally:
            trainer.close()  # joins the workers, so their CPU time is counted below
        env_t["main_cpu"] = time.process_time() - c0
        env_t["workers_cpu"] = children_cpu() - k0
    return wall, dict(trainer.timings), env_t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200, help="Episodes of the throughput run.")
    ap.add_argument("--breakdown-episodes", type=int, default=48, help="Episodes of the in-process breakdown run.")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--selector", default="auto")
    ap.add_argument("--torch-threads", type=int, default=None, help="learner.torch_threads of the throughput run (default: the learner's).")
    ap.add_argument("--skip-breakdown", action="store_true")
    ap.add_argument("--compare", metavar="CHECKOUT", help="Alternate the throughput run of this other "
                    "source checkout with this one's (implies --skip-breakdown).")
    ap.add_argument("--pairs", type=int, default=3, help="Alternated pairs of runs with --compare.")
    ap.add_argument("--json", action="store_true", help="Print the throughput run's figures as one JSON line.")
    args = ap.parse_args()
    if args.compare:
        compare(args)
        return

    cfg = ScenarioConfig(drones=16, periods=8)
    values = load_testbed("dense").values
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")

    # 1. breakdown, everything in this process
    n = args.breakdown_episodes
    if not args.skip_breakdown:
        breakdown(cfg, values, n, args.selector)
    throughput(cfg, values, args)


def breakdown(cfg, values, n, selector) -> None:
    lc = LearnerConfig(episodes=n, workers=0, eval_interval=n, eval_episodes=8, checkpoint_interval=n)
    wall, t, env_t = run(cfg, lc, values, selector)
    parts = {
        "plan generation + execution (world)": env_t["world"],
        "plan selection": env_t["selection"],
        "observations": env_t["observe"],
        "policy + critic forward (rollout)": t.get("policy", 0.0),
        "PPO update": t.get("update_s", 0.0),
        "evaluation (2 × 8 episodes)": t.get("eval_s", 0.0),
        "checkpoints": t.get("checkpoint_s", 0.0),
    }
    # the evaluation worlds are a separate env: their time is in "evaluation", not in env_t
    accounted = sum(parts.values())
    print(f"\nbreakdown, {n} episodes in process (selector {selector}): {wall:.1f} s, "
          f"{n / wall:.2f} episodes/s")
    for k, v in parts.items():
        print(f"  {k:40s} {v:7.2f} s  {100 * v / wall:5.1f} %  {1e3 * v / n:8.1f} ms/episode")
    print(f"  {'other (bookkeeping, logging)':40s} {wall - accounted:7.2f} s  {100 * (wall - accounted) / wall:5.1f} %")
    per_period_sel = 1e3 * env_t["selection"] / (n * cfg.periods)
    per_period_world = 1e3 * env_t["world"] / (n * cfg.periods)
    print(f"  per period: selection {per_period_sel:.1f} ms, world {per_period_world:.1f} ms")



def throughput(cfg, values, args) -> None:
    """2. throughput with the default configuration"""
    n = args.episodes
    lc = LearnerConfig(episodes=n, workers=args.workers)
    if args.torch_threads:
        lc = lc.model_copy(update={"torch_threads": args.torch_threads})
    load0, busy0 = os.getloadavg()[0], machine_busy_s()
    c0, k0 = time.process_time(), children_cpu()
    wall, t, env_t = run(cfg, lc, values, args.selector)
    ours = time.process_time() - c0 + children_cpu() - k0  # workers' start-up included
    others = machine_busy_s() - busy0 - ours
    eps = n / wall
    est = TARGET_EPISODES / eps
    if args.json:
        print(json.dumps({"episodes": n, "wall_s": wall, "episodes_per_s": eps, "est_5000_s": est,
                          "trainer_cpu_s": env_t["main_cpu"], "workers_cpu_s": env_t["workers_cpu"],
                          "rollout_s": t.get("rollout_s", 0.0), "update_s": t.get("update_s", 0.0),
                          "eval_s": t.get("eval_s", 0.0), "others_cpu_s": others,
                          "load_before": load0, "load_after": os.getloadavg()[0]}))
        return
    print(f"\nthroughput, {n} episodes, {args.workers} workers, evaluation every {lc.eval_interval}: "
          f"{wall:.1f} s, {eps:.2f} episodes/s")
    # workers_wall: from handing the episodes out to gathering them (the critic's steps run
    # meanwhile), or with a round trip per period the time spent in them
    print(f"  rollout {t.get('rollout_s', 0):.1f} s (workers' wall {env_t.get('workers_wall', 0):.1f} s), "
          f"update {t.get('update_s', 0):.1f} s, evaluation {t.get('eval_s', 0):.1f} s")
    verdict = "meets" if est <= TARGET_S else "misses"
    print(f"  → {TARGET_EPISODES} episodes ≈ {est:.0f} s ({est / 60:.1f} min): {verdict} the {TARGET_S / 60:.0f}-minute target")
    main_cpu, work_cpu = env_t["main_cpu"], env_t["workers_cpu"]
    # on an idle machine with W ≥ 2 cores the run cannot be faster than its CPU time spread
    # over 2 cores, nor than the trainer's own (serial) CPU time
    idle = max((main_cpu + work_cpu) / 2, main_cpu)
    print(f"  CPU: trainer {main_cpu:.1f} s, workers {work_cpu:.1f} s → on an idle 2-core machine ≥ "
          f"{idle:.0f} s for {n} episodes, ≥ {idle * TARGET_EPISODES / n / 60:.1f} min for {TARGET_EPISODES}")
    print(f"  the rest of the machine used {others:.1f} s of CPU meanwhile")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


def compare(args) -> None:
    """Alternate the other checkout's throughput run and this one's, `--pairs` times."""
    code = versions(args.compare, __file__)
    print(f"before: {code['before']}\nafter:  {code['after']}\n{args.pairs} pairs of {args.episodes} episodes, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'pair':>4} {'code':7} {'load':>5} {'wall s':>7} {'ep/s':>6} {'5000 ≈ min':>10} "
          f"{'trainer CPU':>11} {'workers CPU':>11} {'others CPU':>10}")
    ratios = []
    for pair in range(1, args.pairs + 1):
        got = {}
        for name, root in code.items():
            argv = ["--skip-breakdown", "--episodes", str(args.episodes), "--workers", str(args.workers),
                    "--selector", args.selector]
            if args.torch_threads:
                argv += ["--torch-threads", str(args.torch_threads)]
            r = got[name] = run_json(__file__, root, argv, name)  # this very script on `root`'s code
            print(f"{pair:>4} {name:7} {r['load_before']:5.2f} {r['wall_s']:7.1f} {r['episodes_per_s']:6.2f} "
                  f"{r['est_5000_s'] / 60:10.1f} {r['trainer_cpu_s']:11.1f} {r['workers_cpu_s']:11.1f} "
                  f"{r['others_cpu_s']:10.1f}", flush=True)
        ratios.append(got["after"]["episodes_per_s"] / got["before"]["episodes_per_s"])
    print("throughput after / before per pair: " + ", ".join(f"{x:.2f}" for x in ratios))
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
