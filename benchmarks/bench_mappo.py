"""MAPPO training throughput on the basic scenario (16 drones, 8 periods × 30 minute-steps,
dense testbed) and where the time goes.

Target (issue 11): 5 000 MAPPO episodes in ≤ 15 minutes on the 2-core machine (≥ 5.6 episodes/s;
issue 5 asked for 30 minutes).
Trains --episodes episodes (no evaluation, no files) with the settings recommended for the
shipped run — minibatch 1920 (the whole 8-episode rollout per gradient step: MAPPO's
num_mini_batch = 1) and the learner's defaults, so the bptt kernel (coordinator/bptt.py) with two
update threads — and prints episodes/s, the extrapolation to 5 000 episodes, the split between
the rollout (actor forward, timeslot world, critic pass) and the PPO update (actor and critic
steps, which run side by side), CPU seconds and the load average (on a shared machine the wall
numbers scale with it). --baseline also runs the torch kernel (nn.GRU + autograd, the critic
stepped inside the rollout) in the same invocation, so the two compare as a ratio.

    python benchmarks/bench_mappo.py [--episodes 48] [--minibatch 1920] [--set FIELD=VALUE] [--baseline]
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import yaml

from dorl_runtime.config import ScenarioConfig
from dorl_runtime.coordinator.learner_config import LearnerConfig
from dorl_runtime.coordinator.mappo_trainer import build_mappo_trainer
from dorl_runtime.env.traffic.testbed import load_testbed

TARGET_EPISODES, TARGET_S = 5000, 900.0


def run(cfg: ScenarioConfig, values, fields: dict[str, Any]) -> dict[str, Any]:
    learner = LearnerConfig(eval_interval=0, checkpoint_interval=fields["episodes"], **fields)
    load0 = os.getloadavg()[0]
    trainer = build_mappo_trainer(cfg, learner, values, None, tensorboard=False)
    cpu0 = time.process_time()  # the training's CPU seconds, both threads (not the worlds' set-up)
    t0 = time.perf_counter()
    try:
        trainer.train()
    finally:
        trainer.close()
    wall = time.perf_counter() - t0
    return {"cfg": trainer.cfg, "episodes": trainer.episode, "wall": wall, "cpu": time.process_time() - cpu0,
            "t": trainer.timings, "load": (load0, os.getloadavg()[0])}


def report(r: dict[str, Any]) -> float:
    c, t, n = r["cfg"], r["t"], r["episodes"]
    eps = n / r["wall"]
    print(f"kernel {c.recurrent_kernel}, minibatch {c.minibatch}, chunk {c.chunk_length}, epochs {c.epochs}, "
          f"update threads {c.update_threads if c.recurrent_kernel == 'bptt' else '-'}, torch threads {c.torch_threads}")
    print(f"  {n} episodes in {r['wall']:.1f} s: {eps:.3f} episodes/s; 5 000 episodes ≈ "
          f"{TARGET_EPISODES / eps / 60:.1f} min (target {TARGET_S / 60:.0f} min: {'met' if TARGET_EPISODES / eps <= TARGET_S else 'missed'})")
    per = 8 / n  # seconds per 8 episodes (one update)
    print(f"  per 8-episode update: rollout {t.get('rollout_s', 0) * per:.2f} s (actor {t.get('policy', 0) * per:.2f}, "
          f"timeslot world {t.get('env', 0) * per:.2f}, critic pass {t.get('critic', 0) * per:.2f}), "
          f"PPO update {t.get('update_s', 0) * per:.2f} s", end="")
    if "actor_s" in t:
        print(f" (actor steps {t['actor_s'] * per:.2f} s beside critic steps {t['critic_s'] * per:.2f} s; "
              "the next rollout runs while the critic's finish)")
    else:
        print()
    print(f"  CPU {r['cpu']:.1f} s ({r['cpu'] / r['wall']:.2f} cores, {r['cpu'] * per:.2f} s per update); load average "
          f"{r['load'][0]:.2f} → {r['load'][1]:.2f} on {os.cpu_count()} cores")
    return eps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=48)
    ap.add_argument("--minibatch", type=int, default=1920, help="joint minute-steps per minibatch (1920: one per epoch)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                    help="a learner field, e.g. --set epochs=4 (repeatable)")
    ap.add_argument("--baseline", action="store_true", help="also run the torch kernel, for the ratio")
    a = ap.parse_args()
    cfg = ScenarioConfig()
    values = load_testbed(cfg.testbed).values
    fields: dict[str, Any] = {"episodes": a.episodes, "minibatch": a.minibatch}
    for o in a.overrides:
        key, _, raw = o.partition("=")
        fields[key.strip().removeprefix("learner.")] = yaml.safe_load(raw)
    print(f"MAPPO, {cfg.drones} drones, {cfg.periods} periods × {cfg.timeslots} minute-steps, dense testbed")
    eps = report(run(cfg, values, fields))
    if a.baseline:
        base = report(run(cfg, values, {**fields, "recurrent_kernel": "torch"}))
        print(f"speed-up over the torch kernel: {eps / base:.2f}×")


if __name__ == "__main__":
    main()
