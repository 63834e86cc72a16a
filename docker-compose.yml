# Scale-out layout: every service is a Zenoh client of one router (containers have no multicast,
# so every endpoint is explicit TCP). The same services run as plain processes with `modec <service>`.
# Start:   MODEC_RUN_ID=myrun docker compose up --build
# Results: ./runs/<run_id>/parts/*.json, ./runs/<run_id>/rerun/*.rrd

x-modec: &modec
  build: .
  image: modec:latest
  volumes:
    - ./runs:/runs
  depends_on:
    - zenoh-router

x-actor-env: &actor-env
  MODEC_ACTOR_RUN_ID: ${MODEC_RUN_ID:-compose}
  MODEC_ACTOR_OUT: /runs/${MODEC_RUN_ID:-compose}
  MODEC_ACTOR_ZENOH__MODE: client
  MODEC_ACTOR_ZENOH__CONNECT: '["tcp/zenoh-router:7447"]'
  MODEC_ACTOR_N_ACTORS: "3"
  MODEC_ACTOR_STEPS: ${MODEC_STEPS:-4000}
  MODEC_ACTOR_TASKS: seed10
  MODEC_ACTOR_RUN_ACTORS: &run-actors '["nano-0", "xavier-0", "orin-0"]'

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "${MODEC_ROUTER_PUBLISH:-7447:7447}"  # the check: 127.0.0.1::7447 (loopback, any free port)
    restart: unless-stopped

  budget:
    <<: *modec
    command: ["modec", "budget"]
    environment:
      MODEC_BUDGET_RUN_ID: ${MODEC_RUN_ID:-compose}
      MODEC_BUDGET_OUT: /runs/${MODEC_RUN_ID:-compose}
      MODEC_BUDGET_ZENOH__MODE: client
      MODEC_BUDGET_ZENOH__CONNECT: '["tcp/zenoh-router:7447"]'
      MODEC_BUDGET_RESAMPLE: step
      MODEC_BUDGET_RUN_ACTORS: *run-actors
    restart: unless-stopped

  learner:
    <<: *modec
    command: ["modec", "learner"]
    environment:
      MODEC_LEARNER_RUN_ID: ${MODEC_RUN_ID:-compose}
      MODEC_LEARNER_OUT: /runs/${MODEC_RUN_ID:-compose}
      MODEC_LEARNER_ZENOH__MODE: client
      MODEC_LEARNER_ZENOH__CONNECT: '["tcp/zenoh-router:7447"]'
      MODEC_LEARNER_TASKS: seed10
      MODEC_LEARNER_SAC_PRESET: small
      MODEC_LEARNER_RESUME: "true"
      MODEC_LEARNER_RUN_ACTORS: *run-actors
    restart: unless-stopped

  actor-nano:
    <<: *modec
    command: ["modec", "actor"]
    environment:
      <<: *actor-env
      MODEC_ACTOR_ACTOR_ID: nano-0
      MODEC_ACTOR_DEVICE: nano
      MODEC_ACTOR_ACTOR_INDEX: "0"
    restart: on-failure

  actor-xavier:
    <<: *modec
    command: ["modec", "actor"]
    environment:
      <<: *actor-env
      MODEC_ACTOR_ACTOR_ID: xavier-0
      MODEC_ACTOR_DEVICE: xavier
      MODEC_ACTOR_ACTOR_INDEX: "1"
    restart: on-failure

  actor-orin:
    <<: *modec
    command: ["modec", "actor"]
    environment:
      <<: *actor-env
      MODEC_ACTOR_ACTOR_ID: orin-0
      MODEC_ACTOR_DEVICE: orin
      MODEC_ACTOR_ACTOR_INDEX: "2"
    restart: on-failure
