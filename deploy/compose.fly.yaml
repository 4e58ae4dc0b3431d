# A flying DO-RL swarm in containers on one host: the router, the world service (the simulation's
# stand-in for the street: the true traffic and the ground truth), 16 drones, and a trigger that
# flies episodes on them and prints `dorl evaluate`'s metrics.
#   DORL_ZENOH_PASSWORD=... docker compose -f deploy/compose.fly.yaml up -d
#   DORL_ZENOH_PASSWORD=... docker compose -f deploy/compose.fly.yaml run --rm trigger
# Compose numbers replicas from 1, so `--id auto --id-offset -1` gives drones 0..15. The drones,
# the world and the trigger must agree on the scenario (drones=16, the default 8 periods): change
# `drones=16`, `replicas` and `--agents` together. The EPOS-dataset swarm is compose.yaml.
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

  world:
    image: dorl-runtime:latest
    depends_on: [router]
    command: ["world", "--swarm", "drones", "--connect", "tcp/router:7447", "--testbed", "dense",
              "--set", "drones=16"]
    environment: *auth
    restart: on-failure

  drone:
    image: dorl-runtime:latest
    depends_on: [router]
    # The lean agent entry point, flying: each drone its own policy copy (numpy), plans and stream.
    entrypoint: ["python", "-m", "dorl_runtime.agent"]
    command: ["--id", "auto", "--id-offset", "-1", "--connect", "tcp/router:7447", "--swarm", "drones",
              "--method", "do-rl",
              "--policy", "/opt/dorl/lib/python3.11/site-packages/dorl_runtime/methods/checkpoints/do-rl.npz",
              "--set", "drones=16"]
    environment: *auth
    restart: on-failure
    deploy:
      replicas: 16

  trigger:
    image: dorl-runtime:latest
    depends_on: [router, world, drone]
    profiles: [trigger]
    # Episodes numbered from the wall clock (above any earlier trigger's); no wire bytes from here.
    command: ["swarm", "fly", "--connect", "tcp/router:7447", "--swarm", "drones", "--agents", "16",
              "--seeds", "3", "--ready-timeout", "300", "--json"]
    environment: *auth
