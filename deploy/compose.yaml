# An EPOS swarm over a plan dataset in containers on one host (or a Swarm-mode cluster); the
# flying DO-RL swarm is compose.fly.yaml.
#   DORL_ZENOH_PASSWORD=... docker compose -f deploy/compose.yaml up --scale agent=16 -d
#   DORL_ZENOH_PASSWORD=... docker compose -f deploy/compose.yaml run --rm trigger
# Every agent reads its own agent_<id>.plans from the dataset mounted at /data; Compose numbers
# replicas from 1, so `--id auto --id-offset -1` gives ids 0..N-1. The trigger waits for
# DORL_AGENTS agents (default 16) and runs EPOS.
x-auth: &auth
  DORL_ZENOH_USER: ${DORL_ZENOH_USER:-dorl}
  DORL_ZENOH_PASSWORD: ${DORL_ZENOH_PASSWORD:?set DORL_ZENOH_PASSWORD}

services:
  router:
    build: { context: .., dockerfile: deploy/Dockerfile }
    image: dorl-runtime:latest
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment: *auth
    ports: ["7447:7447"]

  agent:
    image: dorl-runtime:latest
    depends_on: [router]
    # The lean agent entry point (`dorl agent`'s options without the rest of the CLI): ~60 MB.
    entrypoint: ["python", "-m", "dorl_runtime.agent"]
    command: ["--id", "auto", "--id-offset", "-1", "--connect", "tcp/router:7447",
              "--swarm", "demo", "--dataset", "/data"]
    environment: *auth
    volumes: ["${DORL_DATASET:-./dataset}:/data:ro"]
    restart: on-failure
    deploy:
      replicas: 16

  trigger:
    image: dorl-runtime:latest
    depends_on: [router, agent]
    profiles: [trigger]
    command: ["swarm", "run", "--connect", "tcp/router:7447", "--swarm", "demo",
              "--agents", "16", "--runs", "1", "--json"]
    environment: *auth
