#!/usr/bin/env bash
# Run I-EPOS with `dorl epos run` on a dataset folder in I-EPOS's format (agent_<i>.plans, one *.target):
# the global cost of every iteration, then the plan each agent selected (all of it in OUT_DIR/result.json).
# Usage: examples/epos_dataset.sh [OUT_DIR]    (default out/examples/epos; DATASET=folder for your own)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
read -r -a dorl <<<"${DORL:-dorl}"
out="${1:-out/examples/epos}"
dataset="${DATASET:-$here/epos-tiny}"
iterations="${ITERATIONS:-40}"
beta="${BETA:-0}"   # weight of the agents' own plan costs against the goal, in [0, 1]
seed="${SEED:-0}"   # tie-breaking; 0 breaks ties exactly as the Java I-EPOS does
mkdir -p "$out"

epos=("${dorl[@]}" epos run --dataset "$dataset" --iterations "$iterations" --beta "$beta" --seed "$seed")
"${epos[@]}"
"${epos[@]}" --json >"$out/result.json"
final="$(python3 -c 'import json, sys; print(*json.load(open(sys.argv[1]))["selected"][-1])' "$out/result.json")"
echo "selected plan of each agent (agents in id order): $final"
