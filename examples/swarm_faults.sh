#!/usr/bin/env bash
# A Zenoh swarm on this machine (a router, one process per agent) runs I-EPOS over a dataset while a
# fault plan kills one agent and freezes another: the report shows detection, repair and the cost.
# Usage: examples/swarm_faults.sh [OUT_DIR]    (default out/examples/swarm-faults)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
read -r -a dorl <<<"${DORL:-dorl}"
out="${1:-out/examples/swarm-faults}"
dataset="${DATASET:-$here/epos-tiny}"
agents="${AGENTS:-5}"           # agent processes; a run goes on only while most of its agents are left
iterations="${ITERATIONS:-300}" # per run; the freeze must land before the run ends to be seen
runs="${RUNS:-2}"               # the frozen agent, thawed, is back for the next run
if ((agents < 5)); then
  echo "AGENTS=$agents: the plan takes 2 agents away and a run resumes only with a strict majority" \
    "of its agents left: use 5 or more" >&2
  exit 2
fi
rm -rf "$out/dataset" "$out/logs"
mkdir -p "$out/dataset" "$out/logs"

# A dataset of just the swarm's agents (0..AGENTS-1) and the goal, so that the report's fault-free
# comparison runs on the same agents (`swarm up --agents N` compares with the whole folder).
for ((i = 0; i < agents; i++)); do
  cp "$dataset/agent_$i.plans" "$out/dataset/"
done
cp "$dataset"/*.target "$out/dataset/"

cat >"$out/faults.toml" <<'PLAN'
# killed for good when the root reports iteration 3 of the first run
[[fault]]
action = "kill"
at_iteration = 3
agents = [1]

# stopped (SIGSTOP) at iteration 10 for 2 s: the others see it go once its lease runs out
[[fault]]
action = "freeze"
at_iteration = 10
agents = [2]
duration_s = 2.0
PLAN

"${dorl[@]}" swarm up --dataset "$out/dataset" --iterations "$iterations" --runs "$runs" \
  --faults "$out/faults.toml" --log-dir "$out/logs" | tee "$out/report.txt"
