#!/usr/bin/env bash
# The flying swarm of compose.fly.yaml in real containers with podman, by hand: the router, the
# world, N drones and the remote `swarm fly` trigger on one podman network, each container
# running exactly the command line compose.fly.yaml gives it (scaled to N drones, P periods).
# No image registry is needed: the base image is a Debian 12 root made with debootstrap and the
# Python wheels are downloaded on the host (the build itself has no network).
#
#   sudo deploy/podman-fly.sh [DRONES=3] [PERIODS=2] [SEEDS=1]
#
# Needs root, podman, debootstrap and runc (apt-get install podman debootstrap runc). What it
# works around on a kernel/VM like the one it was written on, and why: deploy/README.md.
# Every container and the network are removed on exit, whatever happens. stdout: the trigger's
# JSON report only (everything else goes to stderr).
set -euo pipefail

DRONES=${1:-3}
PERIODS=${2:-2}
SEEDS=${3:-1}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(dirname "$HERE")
WORK=${DORL_PODMAN_WORK:-/var/tmp/dorl-podman}
NET=dorl-fly-$$
PASSWORD=$(head -c 18 /dev/urandom | base64 | tr -d '/+=')
POLICY=/opt/dorl/lib/python3.11/site-packages/dorl_runtime/methods/checkpoints/do-rl.npz
# crun refuses this VM's hybrid cgroup layout; the default rlimits exceed what root may raise here
PODMAN=(podman --runtime runc)
LIMITS=(--ulimit nofile=20000:20000 --ulimit nproc=4096:4096)

cleanup() {
  "${PODMAN[@]}" rm -f -t 2 $("${PODMAN[@]}" ps -aq --filter "label=dorl-fly=$NET") >/dev/null 2>&1 || true
  "${PODMAN[@]}" network rm -f "$NET" >/dev/null 2>&1 || true
}
trap cleanup EXIT

mkdir -p "$WORK"
if ! "${PODMAN[@]}" image exists localhost/dorl-base:bookworm; then
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$WORK/root" \
    http://deb.debian.org/debian >&2
  tar -C "$WORK/root" -c . | "${PODMAN[@]}" import - localhost/dorl-base:bookworm >&2
fi
# the build context: the package only (the checkout's .venv alone is gigabytes)
rm -rf "$WORK/ctx" && mkdir -p "$WORK/ctx/deploy"
cp "$REPO/pyproject.toml" "$REPO/README.md" "$WORK/ctx/"
tar -C "$REPO" --exclude=__pycache__ -cf - dorl_runtime | tar -C "$WORK/ctx" -xf -
cp "$HERE/Dockerfile" "$WORK/ctx/deploy/"
pip download -q -d "$WORK/wheels" "setuptools>=68" wheel "$WORK/ctx"
"${PODMAN[@]}" build "${LIMITS[@]}" --network none -v "$WORK/wheels:/wheels:ro" \
  --build-arg BASE=localhost/dorl-base:bookworm --build-arg "PIP_OPTS=--no-index --find-links /wheels" \
  -t localhost/dorl-runtime:latest -f "$WORK/ctx/deploy/Dockerfile" "$WORK/ctx" >&2

"${PODMAN[@]}" network create "$NET" >/dev/null
run() {  # NAME HOSTNAME [podman options] -- COMMAND...
  local name=$1 host=$2; shift 2
  "${PODMAN[@]}" run -d "${LIMITS[@]}" --network "$NET" --name "$name-$$" --network-alias "$name" \
    --hostname "$host" --label "dorl-fly=$NET" -e DORL_ZENOH_USER=dorl -e DORL_ZENOH_PASSWORD="$PASSWORD" "$@" >/dev/null
}
SCENARIO=(--set "drones=$DRONES" --set "periods=$PERIODS")
run router router localhost/dorl-runtime:latest router --listen tcp/0.0.0.0:7447
run world world localhost/dorl-runtime:latest world --swarm drones --connect tcp/router:7447 --testbed dense "${SCENARIO[@]}"
for i in $(seq 0 $((DRONES - 1))); do
  # as a StatefulSet pod: the host name's ordinal is the drone's id (`--id auto`)
  run "drone-$i" "dorl-drone-$i" --entrypoint python localhost/dorl-runtime:latest -m dorl_runtime.agent \
    --id auto --connect tcp/router:7447 --swarm drones --method do-rl --policy "$POLICY" "${SCENARIO[@]}"
done
"${PODMAN[@]}" run --rm "${LIMITS[@]}" --network "$NET" --label "dorl-fly=$NET" \
  -e DORL_ZENOH_USER=dorl -e DORL_ZENOH_PASSWORD="$PASSWORD" localhost/dorl-runtime:latest \
  swarm fly --connect tcp/router:7447 --swarm drones --agents "$DRONES" --seeds "$SEEDS" \
  --periods "$PERIODS" --ready-timeout 300 --json
