# The base station of a real fleet: the router every robot connects to, the monitor, Prometheus.
# Copy to the base station: both images, this file, deploy/certs/router/ as ./certs/router,
# deploy/certs/base/ as ./certs/base, and a prometheus.yml listing the robots' metrics ports
# (9101-9104 on each robot computer). Then:
#   ROBOTS=r1,r2,r3 docker-compose -f base.yaml up -d
# ROBOTS is the router's access-control list: a robot missing from it is refused everything.
version: "3.8"

services:
  router:
    image: lidarfleet:latest
    restart: unless-stopped
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--acl-robots", "${ROBOTS:?set ROBOTS to the fleet's robot ids}", "--acl-base", "base", "--metrics-addr", "0.0.0.0:9100"]
    environment:
      LIDARFLEET_TLS_DIR: /certs
    volumes: ["./certs/router:/certs:ro"]
    ports: ["7447:7447", "127.0.0.1:9100:9100"]

  monitor:
    image: lidarfleet:latest
    restart: unless-stopped
    depends_on: [router]
    command: ["monitor", "--zenoh-mode", "client", "--connect", "tls/router:7447", "--metrics-addr", "0.0.0.0:9100"]
    environment:
      LIDARFLEET_TLS_DIR: /certs
    volumes: ["./certs/base:/certs:ro"]

  prometheus:
    image: lidarfleet-prometheus:latest
    restart: unless-stopped
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:9090:9090"]
