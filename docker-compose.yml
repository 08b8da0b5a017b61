# A swarm in containers: the same commands `swarmemu run` starts natively.
#   docker compose up --scale agent=4        (SWARM_N must equal the agent count)
#   SWARM_N=6 docker compose up --scale agent=6
# Agents ask the world's join queryable for their id, so --scale just works.
# The log lands in ./runs/compose/run.mcap; then: swarmemu report runs/compose/run.mcap
x-swarmemu: &swarmemu
  build: .
  image: swarmemu:latest
  environment: &env
    SWARMEMU_CONNECT: tcp/router:7447
    SWARMEMU_RUN: ${SWARMEMU_RUN:-compose}
    SWARMEMU_SCENARIO: /app/scenarios/${SCENARIO:-thesis_exchange}.toml
    # the same secret for every process signs the run's messages (docs/reliability.md);
    # empty: nothing is signed or checked
    SWARMEMU_RUN_SECRET: ${SWARMEMU_RUN_SECRET:-}
  depends_on: [router]
  stop_grace_period: 5s

services:
  router:
    <<: *swarmemu
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    depends_on: []
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: *swarmemu
    command: ["record", "--clock", "realtime", "--set", "swarm.n=${SWARM_N:-4}",
              "--out", "/out/run.mcap"]
    volumes: ["./runs/${SWARMEMU_RUN:-compose}:/out"]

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
