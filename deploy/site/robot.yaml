# One real robot: its processes on the robot computer, from the lidarfleet image.
# Copy to the robot with: the image (docker save lidarfleet:latest | ssh ROBOT docker load),
# this file, deploy/certs/<robot>/ as ./certs, and the site's map as ./maps/site.yaml (+ image).
# Then on the robot:  ROBOT=r3 BASE=base.example docker-compose -f robot.yaml up -d
#
# The processes share the robot's network and IPC namespaces (host networking, host IPC and one
# /tmp volume), so clouds go through iceoryx2 shared memory and the processes reach each other on
# loopback; each also holds a mutual-TLS link to the base station's router, which lets this
# robot use only fleet/${ROBOT}/**. Safety never waits on that link.
version: "3.8"

x-robot: &robot
  image: lidarfleet:latest
  restart: unless-stopped
  network_mode: host
  ipc: host
  volumes: ["iox:/tmp", "./certs:/certs:ro", "./maps:/maps:ro"]
  environment: &env
    LIDARFLEET_ROBOT: ${ROBOT:?set ROBOT to this robot's id}
    LIDARFLEET_TLS_DIR: /certs
    # The ingest process over loopback, and the base station's router for what leaves the robot.
    LIDARFLEET_CONNECT: "tcp/127.0.0.1:7451,tls/${BASE:?set BASE to the base station's name}:7447"

services:
  # A VLP-16 on the robot's LAN sends to UDP 2368.
  ingest:
    <<: *robot
    environment:
      <<: *env
      LIDARFLEET_CONNECT: "tls/${BASE}:7447"
    command: ["ingest", "--source", "vlp16-udp:0.0.0.0:2368", "--sensor", "top", "--listen", "tcp/127.0.0.1:7451", "--metrics-addr", "0.0.0.0:9101"]

  preprocess:
    <<: *robot
    command: ["preprocess", "--cloud-sensor", "top", "--listen", "tcp/127.0.0.1:7452", "--metrics-addr", "0.0.0.0:9102"]

  safety:
    <<: *robot
    command: ["safety", "--listen", "tcp/127.0.0.1:7453", "--metrics-addr", "0.0.0.0:9103"]

  localise:
    <<: *robot
    command: ["localise", "--map", "/maps/site.yaml", "--listen", "tcp/127.0.0.1:7454", "--metrics-addr", "0.0.0.0:9104"]

volumes:
  iox:
