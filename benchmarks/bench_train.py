"""DO-RL training throughput on the basic scenario (16 drones, 8 periods, dense testbed, EPOS),
and where the time goes.

Target (issue 5): 5 000 episodes in ≤ 10 minutes on the 2-core machine. Two measurements:
  1. breakdown: a short run with the worlds in the training process, so every second is
     attributed — plan generation/execution, EPOS selection, observations, policy forward,
     PPO update, evaluation, checkpoints;
  2. throughput: the default configuration (2 worker processes) over --episodes episodes,
     extrapolated to 5 000 (or measured, with --episodes 5000).
The machine's load average is printed too: on a shared machine the numbers scale with it.

    python benchmarks/bench_train.py [--episodes 200] [--breakdown-episodes 48] [--selector auto]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.env.traffic.testbed import load_testbed
from dorl_runtime.methods import do_rl

TARGET_EPISODES, TARGET_S = 5000, 600.0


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
    args = ap.parse_args()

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
    wall, t, env_t = run(cfg, lc, values, args.selector)
    eps = n / wall
    est = TARGET_EPISODES / eps
    print(f"\nthroughput, {n} episodes, {args.workers} workers, evaluation every {lc.eval_interval}: "
          f"{wall:.1f} s, {eps:.2f} episodes/s")
    print(f"  rollout {t.get('rollout_s', 0):.1f} s (waiting on workers {env_t.get('workers_wall', 0):.1f} s), "
          f"update {t.get('update_s', 0):.1f} s, evaluation {t.get('eval_s', 0):.1f} s")
    verdict = "meets" if est <= TARGET_S else "misses"
    print(f"  → {TARGET_EPISODES} episodes ≈ {est:.0f} s ({est / 60:.1f} min): {verdict} the {TARGET_S / 60:.0f}-minute target")
    main_cpu, work_cpu = env_t["main_cpu"], env_t["workers_cpu"]
    # on an idle machine with W ≥ 2 cores the run cannot be faster than its CPU time spread
    # over 2 cores, nor than the trainer's own (serial) CPU time
    idle = max((main_cpu + work_cpu) / 2, main_cpu)
    print(f"  CPU: trainer {main_cpu:.1f} s, workers {work_cpu:.1f} s → on an idle 2-core machine ≥ "
          f"{idle:.0f} s for {n} episodes, ≥ {idle * TARGET_EPISODES / n / 60:.1f} min for {TARGET_EPISODES}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
