# One image for every role of a swarm: `dorl router`, `dorl world`, `dorl agent` (EPOS agents and
# flying drones), `dorl learner` (with EXTRAS, below), and the triggers `dorl swarm run` /
# `dorl swarm fly --connect`. Agents never import torch, so by default the image installs the
# core package only.
#
# BASE: python:3.11-slim from a registry, or a local Debian 12 root with python3 and python3-venv
# (deploy/podman-fly.sh builds one with debootstrap where no registry is reachable). Both have
# Python 3.11, so the paths below are the same on both.
ARG BASE=python:3.11-slim
FROM ${BASE}
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dorl_runtime ./dorl_runtime
# PIP_OPTS: e.g. "--no-index --find-links /wheels" with a wheelhouse mounted at build time
# (`podman build -v DIR:/wheels:ro`), where the build cannot reach PyPI itself.
ARG PIP_OPTS=""
# EXTRAS: "[learner]" adds torch for `dorl learner` (tag that image dorl-runtime:learner); the
# other roles never import torch.
ARG EXTRAS=""
# A virtual environment at a fixed place: Debian's own Python refuses `pip install` (PEP 668), and
# the manifests name files inside it.
RUN python3 -m venv /opt/dorl && /opt/dorl/bin/pip install --no-cache-dir ${PIP_OPTS} ".${EXTRAS}" && rm -rf /app/dorl_runtime
ENV PATH=/opt/dorl/bin:$PATH
# The shipped do-rl policy is package data (pyproject.toml); deploy/ names it by this path, so the
# build fails here rather than the drones at start if it ever moves.
RUN test -f /opt/dorl/lib/python3.11/site-packages/dorl_runtime/methods/checkpoints/do-rl.npz
# Unprivileged at run time; an EPOS dataset is mounted read-only at /data.
RUN useradd --system --uid 10001 dorl
USER dorl
ENTRYPOINT ["dorl"]
CMD ["router", "--listen", "tcp/0.0.0.0:7447"]
