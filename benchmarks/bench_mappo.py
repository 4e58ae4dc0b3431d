"""MAPPO training throughput on the basic scenario (16 drones, 8 periods × 30 minute-steps,
dense testbed) and where the time goes.

Target (issue 5): 5 000 MAPPO episodes in ≤ 30 minutes on the 2-core machine. Trains --episodes
episodes (no evaluation) with the shipped run's settings (minibatch 480) or the learner's default
(--minibatch 64) and prints episodes/s, the extrapolation to 5 000 episodes, the split between
the rollout (policy forward vs timeslot world) and the PPO update, CPU seconds and the load
average (on a shared machine the wall numbers scale with it).

    python benchmarks/bench_mappo.py [--episodes 48] [--minibatch 480]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.mappo import build_mappo_trainer
from dorl_runtime.env.traffic.testbed import load_testbed

TARGET_EPISODES, TARGET_S = 5000, 1800.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=48)
    ap.add_argument("--minibatch", type=int, default=480)
    a = ap.parse_args()
    cfg = ScenarioConfig()
    values = load_testbed(cfg.testbed).values
    learner = LearnerConfig(episodes=a.episodes, eval_interval=0, minibatch=a.minibatch,
                            checkpoint_interval=max(a.episodes, 1))
    load0 = os.getloadavg()[0]
    cpu0 = time.process_time()
    with tempfile.TemporaryDirectory() as out:
        trainer = build_mappo_trainer(cfg, learner, values, out, tensorboard=False)
        t0 = time.perf_counter()
        try:
            trainer.train()
        finally:
            trainer.close()
        wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    t = trainer.timings
    eps = trainer.episode / wall
    print(f"MAPPO, {cfg.drones} drones, {cfg.periods} periods × {cfg.timeslots} minute-steps, minibatch {a.minibatch}")
    print(f"{trainer.episode} episodes in {wall:.1f} s: {eps:.3f} episodes/s; 5 000 episodes ≈ "
          f"{TARGET_EPISODES / eps / 60:.1f} min (target {TARGET_S / 60:.0f} min)")
    print(f"rollout {t.get('rollout_s', 0):.1f} s (policy {t.get('policy', 0):.1f} s, timeslot world "
          f"{t.get('env', 0):.1f} s), PPO update {t.get('update_s', 0):.1f} s, checkpoint {t.get('checkpoint_s', 0):.1f} s")
    print(f"CPU {cpu:.1f} s; load average {load0:.2f} → {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
