# lidarfleet across hosts: a base station (router + monitor) and two robots, each robot on its own
# network, joined to the base only through the router, so that one robot's link can be cut.
# Build the image first: bash deploy/build-image.sh ; then: docker-compose up (or docker compose up)
#
# A robot is a group of containers sharing one network namespace and one IPC namespace (those of
# its simulator container), with one /tmp volume: as processes on one robot computer do, they
# hand clouds over in iceoryx2 shared memory and talk Zenoh over loopback, each also connected to
# the router for what leaves the robot. Ports inside a robot (loopback Zenoh 745x, metrics 910x)
# are distinct because its processes share one network namespace.
#
# Every link to the router is mutual TLS: each host holds its own identity from `lidarfleet
# certs` (deploy/certs/<name>, mounted read-only at /certs; build-image.sh makes them), and the
# router lets robot rN use only fleet/rN/** (its --acl-robots) and the base station everything.
version: "3.8"

x-image: &image
  image: lidarfleet:latest
  restart: unless-stopped

services:
  router:
    <<: *image
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--acl-robots", "r1,r2", "--acl-base", "base", "--metrics-addr", "0.0.0.0:9100"]
    environment:
      LIDARFLEET_TLS_DIR: /certs
    volumes: ["./deploy/certs/router:/certs:ro"]
    networks: [base, robot1, robot2]
    # The host's loopback reaches the fleet too (operators' tools, the Compose test).
    ports: ["127.0.0.1:7447:7447"]

  monitor:
    <<: *image
    depends_on: [router]
    command: ["monitor", "--zenoh-mode", "client", "--connect", "tls/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    environment:
      LIDARFLEET_TLS_DIR: /certs
    volumes: ["./deploy/certs/base:/certs:ro"]
    networks: [base]

  # Prometheus scrapes every process (deploy/prometheus.yml); it joins the robots' networks to
  # reach them, and answers on the host's loopback only.
  prometheus:
    image: lidarfleet-prometheus:latest
    restart: unless-stopped
    depends_on: [router]
    networks: [base, robot1, robot2]
    ports: ["127.0.0.1:9090:9090"]

  # Robot r1: the simulator owns the robot's network and IPC namespaces.
  r1-sim:
    <<: *image
    depends_on: [router]
    environment:
      LIDARFLEET_ROBOT: r1
      LIDARFLEET_CONNECT: "tls/router:7447"
      LIDARFLEET_TLS_DIR: /certs
    command: ["sim", "--fleet-index", "0", "--obey-safety", "--listen", "tcp/127.0.0.1:7451", "--metrics-addr", "0.0.0.0:9101"]
    networks: [robot1]
    # A link whose peer went silent is given up after ~13 s of retransmissions rather than
    # Linux's default ~15 min, so Zenoh reconnects as soon as the network is back (a link cut
    # while data was in flight otherwise waits out the retransmission back-off: ~25 s here).
    sysctls: {net.ipv4.tcp_retries2: "5"}
    ipc: shareable
    shm_size: "256m"
    volumes: ["r1-tmp:/tmp", "./deploy/certs/r1:/certs:ro"]

  r1-preprocess:
    <<: *image
    depends_on: [r1-sim]
    environment: &r1
      LIDARFLEET_ROBOT: r1
      # The robot's simulator over loopback, and the router for what leaves the robot.
      LIDARFLEET_CONNECT: "tcp/127.0.0.1:7451,tls/router:7447"
      LIDARFLEET_TLS_DIR: /certs
    command: ["preprocess", "--cloud-sensor", "top", "--listen", "tcp/127.0.0.1:7452", "--metrics-addr", "0.0.0.0:9102"]
    network_mode: "service:r1-sim"
    ipc: "service:r1-sim"
    volumes: ["r1-tmp:/tmp", "./deploy/certs/r1:/certs:ro"]

  r1-safety:
    <<: *image
    depends_on: [r1-sim]
    environment: *r1
    command: ["safety", "--listen", "tcp/127.0.0.1:7453", "--metrics-addr", "0.0.0.0:9103"]
    network_mode: "service:r1-sim"
    ipc: "service:r1-sim"
    volumes: ["r1-tmp:/tmp", "./deploy/certs/r1:/certs:ro"]

  r1-localise:
    <<: *image
    depends_on: [r1-sim]
    environment: *r1
    command: ["localise", "--map", "/maps/office.yaml", "--walls", "at-faces", "--listen", "tcp/127.0.0.1:7454", "--metrics-addr", "0.0.0.0:9104"]
    network_mode: "service:r1-sim"
    ipc: "service:r1-sim"
    volumes: ["r1-tmp:/tmp", "./deploy/certs/r1:/certs:ro"]

  # Robot r2: the same group.
  r2-sim:
    <<: *image
    depends_on: [router]
    environment:
      LIDARFLEET_ROBOT: r2
      LIDARFLEET_CONNECT: "tls/router:7447"
      LIDARFLEET_TLS_DIR: /certs
    command: ["sim", "--fleet-index", "1", "--obey-safety", "--listen", "tcp/127.0.0.1:7451", "--metrics-addr", "0.0.0.0:9101"]
    networks: [robot2]
    # A link whose peer went silent is given up after ~13 s of retransmissions rather than
    # Linux's default ~15 min, so Zenoh reconnects as soon as the network is back (a link cut
    # while data was in flight otherwise waits out the retransmission back-off: ~25 s here).
    sysctls: {net.ipv4.tcp_retries2: "5"}
    ipc: shareable
    shm_size: "256m"
    volumes: ["r2-tmp:/tmp", "./deploy/certs/r2:/certs:ro"]

  r2-preprocess:
    <<: *image
    depends_on: [r2-sim]
    environment: &r2
      LIDARFLEET_ROBOT: r2
      # The robot's simulator over loopback, and the router for what leaves the robot.
      LIDARFLEET_CONNECT: "tcp/127.0.0.1:7451,tls/router:7447"
      LIDARFLEET_TLS_DIR: /certs
    command: ["preprocess", "--cloud-sensor", "top", "--listen", "tcp/127.0.0.1:7452", "--metrics-addr", "0.0.0.0:9102"]
    network_mode: "service:r2-sim"
    ipc: "service:r2-sim"
    volumes: ["r2-tmp:/tmp", "./deploy/certs/r2:/certs:ro"]

  r2-safety:
    <<: *image
    depends_on: [r2-sim]
    environment: *r2
    command: ["safety", "--listen", "tcp/127.0.0.1:7453", "--metrics-addr", "0.0.0.0:9103"]
    network_mode: "service:r2-sim"
    ipc: "service:r2-sim"
    volumes: ["r2-tmp:/tmp", "./deploy/certs/r2:/certs:ro"]

  # r2 is a robot too small to localise itself: its localiser runs on the base station, a
  # client of the router with the base's identity, taking r2's projected scans and odometry
  # through r2's TLS link and publishing r2's poses back through it (DESIGN.md: localisation
  # runs on the robot or the base).
  r2-localise:
    <<: *image
    depends_on: [router]
    environment:
      LIDARFLEET_ROBOT: r2
      LIDARFLEET_TLS_DIR: /certs
    command: ["localise", "--map", "/maps/office.yaml", "--walls", "at-faces", "--zenoh-mode", "client", "--connect", "tls/router:7447", "--metrics-addr", "0.0.0.0:9104"]
    networks: [base]
    volumes: ["./deploy/certs/base:/certs:ro"]

networks:
  base:
  robot1:
  robot2:

volumes:
  r1-tmp:
  r2-tmp:
