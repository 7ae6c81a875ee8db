# lidarfleet across hosts: a base station (router + monitor) and two robots, each robot on its own
# network, joined to the base only through the router, so that one robot's link can be cut.
# Build the image first: bash deploy/build-image.sh ; then: docker-compose up (or docker compose up)
version: "3.8"

x-robot: &robot
  image: lidarfleet:latest
  restart: unless-stopped
  depends_on: [router]

services:
  router:
    image: lidarfleet:latest
    restart: unless-stopped
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--metrics-addr", "0.0.0.0:9100"]
    networks: [base, robot1, robot2]

  monitor:
    image: lidarfleet:latest
    restart: unless-stopped
    depends_on: [router]
    command: ["monitor", "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    networks: [base]

  r1-sim:
    <<: *robot
    command: ["sim", "--robot", "r1", "--fleet-index", "0", "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    networks: [robot1]
    shm_size: "256m"

  r2-sim:
    <<: *robot
    command: ["sim", "--robot", "r2", "--fleet-index", "1", "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    networks: [robot2]
    shm_size: "256m"

networks:
  base:
  robot1:
  robot2:
