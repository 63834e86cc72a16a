# Laid over docker-compose.yml where no image registry can be reached (eclipse/zenoh cannot be
# pulled): the router is `modec router` from the project's image; the services are unchanged.
#   deploy/docker/prepare        # the base from Debian packages, the wheelhouse, modec:latest
#   MODEC_RUN_ID=myrun docker-compose -f docker-compose.yml -f docker-compose.offline.yml up --no-build
# (`docker compose` where Compose v2 is installed.)

services:
  zenoh-router:
    image: ${MODEC_IMAGE:-modec:latest}
    command: ["modec", "router"]
    environment:
      MODEC_ROUTER_LISTEN: '["tcp/0.0.0.0:7447"]'
