# The secure profile without a registry: laid over docker-compose.yml, docker-compose.secure.yml
# and docker-compose.offline.yml, in that order. `modec router` takes the router's TLS triple, the
# user dictionary and the access-control list (deploy/secure/acl.json, the same block as
# deploy/secure/router.json5's: python -m modec.wire.security acl --actors nano-0,xavier-0,orin-0).
#   docker-compose -f docker-compose.yml -f docker-compose.secure.yml \
#     -f docker-compose.offline.yml -f docker-compose.offline-secure.yml up --no-build

services:
  zenoh-router:
    command: ["modec", "router"]
    volumes:
      - ./deploy/secure/acl.json:/etc/zenoh/acl.json:ro
    environment:
      MODEC_ROUTER_LISTEN: '["tls/0.0.0.0:7447"]'
      MODEC_ROUTER_TLS_ROOT_CA: /certs/ca.pem
      MODEC_ROUTER_TLS_CERT: /certs/router.pem
      MODEC_ROUTER_TLS_KEY: /run/secrets/router_key
      MODEC_ROUTER_USERS_FILE: /run/secrets/zenoh_users
      MODEC_ROUTER_ACL_FILE: /etc/zenoh/acl.json
