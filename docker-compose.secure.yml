# The secure profile (docs/security.md), laid over docker-compose.yml:
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
# Mutual TLS to the router, a user and password per service, and the router's access-control list
# (deploy/secure/router.json5). Certificates (public) come from ${MODEC_SECRETS:-./secrets}/certs;
# each service gets only its own private key and password, as compose secrets (/run/secrets/...).
# The identity of a service is its certificate's common name and its user name: learner, budget,
# actor.<actor_id>. No password is an environment value or a setting: only the path of its file.

x-certs: &certs "${MODEC_SECRETS:-./secrets}/certs:/certs:ro"  # added to each service's volumes

services:
  zenoh-router:
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/secure/router.json5:/etc/zenoh/router.json5:ro
      - *certs
    secrets: [router_key, zenoh_users]

  budget:
    volumes: [*certs]
    secrets: [budget_key, budget_password]
    environment:
      MODEC_BUDGET_ZENOH__CONNECT: '["tls/zenoh-router:7447"]'
      MODEC_BUDGET_ZENOH__TLS_ROOT_CA: /certs/ca.pem
      MODEC_BUDGET_ZENOH__TLS_CERT: /certs/budget.pem
      MODEC_BUDGET_ZENOH__TLS_KEY: /run/secrets/budget_key
      MODEC_BUDGET_ZENOH__USER: budget
      MODEC_BUDGET_ZENOH__PASSWORD_FILE: /run/secrets/budget_password

  learner:
    volumes: [*certs]
    secrets: [learner_key, learner_password]
    environment:
      MODEC_LEARNER_ZENOH__CONNECT: '["tls/zenoh-router:7447"]'
      MODEC_LEARNER_ZENOH__TLS_ROOT_CA: /certs/ca.pem
      MODEC_LEARNER_ZENOH__TLS_CERT: /certs/learner.pem
      MODEC_LEARNER_ZENOH__TLS_KEY: /run/secrets/learner_key
      MODEC_LEARNER_ZENOH__USER: learner
      MODEC_LEARNER_ZENOH__PASSWORD_FILE: /run/secrets/learner_password

  actor-nano:
    volumes: [*certs]
    secrets: [actor_nano_key, actor_nano_password]
    environment:
      MODEC_ACTOR_ZENOH__CONNECT: '["tls/zenoh-router:7447"]'
      MODEC_ACTOR_ZENOH__TLS_ROOT_CA: /certs/ca.pem
      MODEC_ACTOR_ZENOH__TLS_CERT: /certs/actor.nano-0.pem
      MODEC_ACTOR_ZENOH__TLS_KEY: /run/secrets/actor_nano_key
      MODEC_ACTOR_ZENOH__USER: actor.nano-0
      MODEC_ACTOR_ZENOH__PASSWORD_FILE: /run/secrets/actor_nano_password

  actor-xavier:
    volumes: [*certs]
    secrets: [actor_xavier_key, actor_xavier_password]
    environment:
      MODEC_ACTOR_ZENOH__CONNECT: '["tls/zenoh-router:7447"]'
      MODEC_ACTOR_ZENOH__TLS_ROOT_CA: /certs/ca.pem
      MODEC_ACTOR_ZENOH__TLS_CERT: /certs/actor.xavier-0.pem
      MODEC_ACTOR_ZENOH__TLS_KEY: /run/secrets/actor_xavier_key
      MODEC_ACTOR_ZENOH__USER: actor.xavier-0
      MODEC_ACTOR_ZENOH__PASSWORD_FILE: /run/secrets/actor_xavier_password

  actor-orin:
    volumes: [*certs]
    secrets: [actor_orin_key, actor_orin_password]
    environment:
      MODEC_ACTOR_ZENOH__CONNECT: '["tls/zenoh-router:7447"]'
      MODEC_ACTOR_ZENOH__TLS_ROOT_CA: /certs/ca.pem
      MODEC_ACTOR_ZENOH__TLS_CERT: /certs/actor.orin-0.pem
      MODEC_ACTOR_ZENOH__TLS_KEY: /run/secrets/actor_orin_key
      MODEC_ACTOR_ZENOH__USER: actor.orin-0
      MODEC_ACTOR_ZENOH__PASSWORD_FILE: /run/secrets/actor_orin_password

secrets:
  router_key: {file: "${MODEC_SECRETS:-./secrets}/keys/router.key"}
  zenoh_users: {file: "${MODEC_SECRETS:-./secrets}/zenoh_users.txt"}
  budget_key: {file: "${MODEC_SECRETS:-./secrets}/keys/budget.key"}
  budget_password: {file: "${MODEC_SECRETS:-./secrets}/passwords/budget"}
  learner_key: {file: "${MODEC_SECRETS:-./secrets}/keys/learner.key"}
  learner_password: {file: "${MODEC_SECRETS:-./secrets}/passwords/learner"}
  actor_nano_key: {file: "${MODEC_SECRETS:-./secrets}/keys/actor.nano-0.key"}
  actor_nano_password: {file: "${MODEC_SECRETS:-./secrets}/passwords/actor.nano-0"}
  actor_xavier_key: {file: "${MODEC_SECRETS:-./secrets}/keys/actor.xavier-0.key"}
  actor_xavier_password: {file: "${MODEC_SECRETS:-./secrets}/passwords/actor.xavier-0"}
  actor_orin_key: {file: "${MODEC_SECRETS:-./secrets}/keys/actor.orin-0.key"}
  actor_orin_password: {file: "${MODEC_SECRETS:-./secrets}/passwords/actor.orin-0"}
