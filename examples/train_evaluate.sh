#!/usr/bin/env bash
# Train DO-RL (PPO directions + EPOS plans) for a few episodes on the shipped dense testbed, then
# evaluate the trained policy against EPOS alone and greedy drones on the same evaluation episodes.
# Usage: examples/train_evaluate.sh [OUT_DIR]    (default out/examples/train-evaluate; a new folder each time)
set -euo pipefail

read -r -a dorl <<<"${DORL:-dorl}"
out="${1:-out/examples/train-evaluate}"
episodes="${EPISODES:-32}"  # the paper trains 5000
drones="${DRONES:-4}"
periods="${PERIODS:-4}"     # 30-minute periods per episode
plans="${PLANS:-16}"        # plans each drone draws per direction (the paper: 64)
envs="${ENVS:-4}"           # episodes per PPO update
hidden="${HIDDEN:-32}"      # GRU units per layer (the paper: 64)
epochs="${EPOCHS:-5}"       # PPO epochs per update
seeds="${SEEDS:-3}"         # evaluation episodes, seeds 0..SEEDS-1
workers="${WORKERS:-0}"     # world processes; 0 steps small worlds in the trainer, faster than sending them
mkdir -p "$out"

scenario=(--drones "$drones" --periods "$periods" --set "plans.per_group=$plans")
# The training ends with one evaluation on the same episodes as `dorl evaluate --seeds $seeds`.
"${dorl[@]}" train --method do-rl --episodes "$episodes" --out "$out/run" --no-progress "${scenario[@]}" \
  --set "learner.envs=$envs" --set "learner.workers=$workers" --set "learner.hidden=$hidden" \
  --set "learner.epochs=$epochs" --set "learner.eval_interval=$episodes" --set "learner.eval_episodes=$seeds"

"${dorl[@]}" evaluate --method do-rl --checkpoint "$out/run" --seeds "$seeds" "${scenario[@]}" --json \
  >"$out/evaluate-do-rl.json"
for method in epos greedy; do
  "${dorl[@]}" evaluate --method "$method" --seeds "$seeds" "${scenario[@]}" --json >"$out/evaluate-$method.json"
done

python3 - "$out" <<'TABLE'
import json, sys
print(f"{'method':8} {'overall':>9} {'efficiency':>10} {'accuracy':>9} {'energy':>7}   (mean over seeds)")
for method in ("do-rl", "epos", "greedy"):
    m = json.load(open(f"{sys.argv[1]}/evaluate-{method}.json"))["metrics"]
    print(f"{method:8} {m['overall']['mean']:9.4f} {m['efficiency']['mean']:10.4f} "
          f"{m['accuracy']['mean']:9.4f} {m['energy']['mean']:7.4f}")
TABLE
