#!/usr/bin/env bash
# Build a traffic testbed (vehicles per cell and minute) by simulating a SUMO scenario with libsumo:
# the generated grid city, or your own scenario (NET=your.net.xml ROUTES=your.rou.xml), then describe it.
# Usage: examples/build_testbed.sh [OUT_DIR]    (default out/examples/testbed)
set -euo pipefail

read -r -a dorl <<<"${DORL:-dorl}"
out="${1:-out/examples/testbed}"
periods="${PERIODS:-2}"       # 30-minute periods counted (the shipped testbeds have 100)
warmup="${WARMUP:-5}"         # minutes simulated before period 0 so that the roads fill up
variant="${VARIANT:-sparse}"  # grid city demand: sparse (a few hundred vehicles an hour) or dense
start_hour="${START_HOUR:-8}" # grid city clock at period 0: 8 starts in the morning rush
mkdir -p "$out"

if [[ -n "${NET:-}" ]]; then
  scenario=(--net "$NET" --routes "${ROUTES:?ROUTES: the route files of NET, comma separated}")
else
  scenario=(--source grid --variant "$variant" --start-hour "$start_hour")
fi
# unset, a user's scenario keeps the seed written in its own files
seed=()
if [[ -n "${SEED:-}" ]]; then
  seed=(--seed "$SEED")
fi

"${dorl[@]}" traffic build "${scenario[@]}" "${seed[@]}" --periods "$periods" --warmup "$warmup" \
  --out "$out/testbed.npz" --no-progress
"${dorl[@]}" traffic info "$out/testbed.npz"
"${dorl[@]}" traffic info --json "$out/testbed.npz" >"$out/info.json"
echo "testbed $out/testbed.npz, description $out/info.json"
