# flipteam on one machine: a Zenoh router in the middle, and vehicle v1 = plant + arbiter + its standby
# arbiter + operator (the standby follows the arbiter and takes the vehicle over if it dies).
#   docker compose -f docker/compose.yaml up --build
# More vehicles: python3 docker/fleet.py 10 > docker/compose.fleet.yaml, then add
#   -f docker/compose.fleet.yaml   (v2..v10, each its own id, plant, arbiter and operator; see README.md).
# Every service's entry command is run outside a container by tests/test_docker.py.
name: flipteam

x-flipteam: &flipteam
  image: flipteam:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  init: true
  stop_grace_period: 10s
  read_only: true
  tmpfs: [/tmp]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

x-health: &health  # each probe costs ~75 ms of CPU: a large fleet wants a longer interval (README.md)
  interval: ${FLIPTEAM_HEALTH_INTERVAL:-30s}
  timeout: 10s
  retries: 3
  start_period: 30s
  start_interval: 1s

services:
  router:
    <<: *flipteam
    # FLIPTEAM_PEER_ROUTERS: comma-separated routers on other machines (empty: none), e.g.
    # tcp/site-b.example:7447; each side may list the other, and a router retries until it is up.
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--connect", "${FLIPTEAM_PEER_ROUTERS:-}"]
    ports:
      - "${FLIPTEAM_ROUTER_PORT:-7447}:7447/tcp"  # routers, arbiters and operators on other machines
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "arbiter.tools.health", "--connect", "tcp/127.0.0.1:7447"]

  arbiter:
    <<: *flipteam
    command: ["arbiter", "--vehicle", "v1", "--mavlink", "udpin:0.0.0.0:14540",
              "--connect", "tcp/router:7447", "--mode", "client"]
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "arbiter.tools.health", "--connect", "tcp/router:7447",
             "--alive", "flipteam/v1/arbiter/alive"]

  arbiter-standby:  # issue 27: follows the arbiter's stream, sends nothing; takes over when its lease goes
    <<: *flipteam
    command: ["arbiter", "--role", "standby", "--vehicle", "v1", "--mavlink", "udpin:0.0.0.0:14541",
              "--connect", "tcp/router:7447", "--mode", "client"]
    depends_on:
      router: {condition: service_healthy}
    healthcheck:  # healthy = an arbiter holds the lease and a standby is ready (redundancy is there)
      <<: *health
      test: ["CMD", "python", "-m", "arbiter.tools.health", "--connect", "tcp/router:7447",
             "--failover", "v1"]

  plant:
    <<: *flipteam
    # a MAVLink link to each arbiter, as a PX4 has several MAVLink instances
    command: ["plant", "--mavlink", "udpout:arbiter:14540", "--mavlink", "udpout:arbiter-standby:14541",
              "--clock", "realtime"]
    depends_on:  # their names must resolve before udpout opens
      arbiter: {condition: service_started}
      arbiter-standby: {condition: service_started}
    healthcheck:  # healthy = its telemetry reaches the arbiter, which publishes the vehicle's state
      <<: *health
      test: ["CMD", "python", "-m", "arbiter.tools.health", "--connect", "tcp/router:7447",
             "--sample", "flipteam/v1/state", "--within", "5"]

  operator:
    <<: *flipteam
    command: ["operator", "--vehicle", "v1", "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "arbiter.tools.health", "--connect", "tcp/router:7447",
             "--alive", "flipteam/v1/operator/alive"]
