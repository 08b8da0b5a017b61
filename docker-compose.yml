# A swarm in containers: the same processes `swarmemu run` starts natively.
#   scripts/docker-wheels                      # wheelhouse for the image (no network in the build)
#   SWARM_N=6 docker compose up --build        # 6 agents; `docker compose up` returns at the end
#   SWARM_N=6 docker compose up --scale agent=6   # the same: --scale needs SWARM_N to match
#   SWARMEMU_SET="run.duration_s=30 run.hover_s=5" docker compose up   # overrides, every service
#   BASE_IMAGE=swarmemu-base:local ...          # no Docker Hub here: scripts/docker-base
# The world takes swarm.n = SWARM_N agents (default 4); agents ask its join queryable for
# their id. Outputs: ./runs/<SWARMEMU_RUN>/ (run.mcap, report.json, order.png,
# trajectories.png), written by the recorder at the end. docs/deploy.md has the rest.
x-swarmemu: &swarmemu
  image: ${SWARMEMU_IMAGE:-swarmemu:latest}
  pull_policy: never  # built by the router service below (one build, not one per service)
  environment: &env
    SWARMEMU_CONNECT: tcp/router:7447
    SWARMEMU_RUN: ${SWARMEMU_RUN:-compose}
    SWARMEMU_SCENARIO: /app/scenarios/${SCENARIO:-thesis_exchange}.toml
    SWARMEMU_SET: "${SWARMEMU_SET:-}"
  depends_on:
    router:
      condition: service_healthy
  stop_grace_period: 5s

services:
  router:
    <<: *swarmemu
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    pull_policy: build
    # serves until the run's summary is out and its recorder has finished, so that
    # `docker compose up` returns when the run is over
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--until-done", "${SWARMEMU_RUN:-compose}"]
    depends_on: {}
    healthcheck:
      # a real Zenoh session to the router, not a port probe
      test: ["CMD", "swarmemu", "router", "--check", "tcp/127.0.0.1:7447", "--timeout", "2"]
      interval: 2s
      timeout: 5s
      retries: 30
      start_period: 1s
    ports: ["127.0.0.1:${SWARMEMU_PORT:-7447}:7447"]

  recorder:
    <<: *swarmemu
    command: ["record", "--clock", "realtime", "--set", "swarm.n=${SWARM_N:-4}",
              "--out", "/out/run.mcap", "--report"]
    volumes: ["${SWARMEMU_OUT:-./runs}/${SWARMEMU_RUN:-compose}:/out"]

  netem:
    <<: *swarmemu
    command: ["netem", "--clock", "realtime", "--set", "swarm.n=${SWARM_N:-4}"]

  world:
    <<: *swarmemu
    command: ["world", "--clock", "realtime", "--set", "swarm.n=${SWARM_N:-4}",
              "--wait", "recorder,netem"]

  agent:
    <<: *swarmemu
    command: ["agent", "--clock", "realtime", "--set", "swarm.n=${SWARM_N:-4}"]
    deploy:
      replicas: ${SWARM_N:-4}

  dashboard:
    <<: *swarmemu
    command: ["dashboard"]
    profiles: ["dashboard"]
    stdin_open: true
    tty: true
