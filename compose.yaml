# The mavnav topology on one keyspace (prefix "mav"), with a Zenoh router and explicit endpoints:
# multicast scouting is off everywhere (it fails silently in containers).
#
#   docker compose up                        # router + simulator + pilot flying it (vehicle sim0)
#   docker compose --profile sitl up         # + the Tello emulator and the edge flying it (sitl0)
#   docker compose --profile drone up        # + the edge on the host, next to the real Tello (mav0)
#   docker compose --profile train up --scale worker=4   # + a trainer and 4 remote sim workers
#
# The edge of the "drone" profile uses host networking: the Tello sends state (UDP 8890) and video
# (UDP 11111) to the host that joined its Wi-Fi, and the edge must receive them there. It reaches
# the router through the port the router publishes on the host (7447).
# tests/integration/test_compose.py parses every command below with the program's own parser
# and runs the same topology as processes.

x-mavnav: &mavnav
  image: mavnav:latest
  build: { context: ., dockerfile: deploy/Dockerfile }
  depends_on: [router]
  restart: unless-stopped
  environment:
    OMP_NUM_THREADS: "1"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes: ["./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro"]
    ports: ["7447:7447"]
    restart: unless-stopped

  sim:
    <<: *mavnav
    command: ["sim", "--arena", "hallway", "--vehicle", "sim0",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]

  gcs:
    <<: *mavnav
    command: ["gcs", "fly", "--takeoff", "--vehicle", "sim0",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]

  sim-tello:
    <<: *mavnav
    profiles: [sitl]
    command: ["sim", "--tello", "--arena", "hallway", "--tello-cmd-port", "8889",
              "--tello-state-port", "8890", "--tello-video-port", "11111"]

  edge-sitl:
    <<: *mavnav
    profiles: [sitl]
    depends_on: [router, sim-tello]
    # --insecure: this profile's router is plain TCP (deploy/zenoh), so anyone on its network could
    # command the vehicle; the edge refuses a Tello not on its own machine without it.
    command: ["edge", "--tello-ip", "sim-tello", "--tello-cmd-port", "8889",
              "--tello-state-port", "8890", "--tello-video-port", "11111", "--vehicle", "sitl0",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast", "--insecure"]

  gcs-sitl:
    <<: *mavnav
    profiles: [sitl]
    command: ["gcs", "fly", "--takeoff", "--vehicle", "sitl0",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]

  edge:
    <<: *mavnav
    profiles: [drone]
    network_mode: host
    # --insecure, as above: for a real drone prefer the secure profile (docs/deployment.md).
    command: ["edge", "--tello-ip", "192.168.10.1", "--tello-cmd-port", "8889",
              "--tello-state-port", "8890", "--tello-video-port", "11111", "--vehicle", "mav0",
              "--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447", "--no-multicast", "--insecure"]

  gcs-drone:
    <<: *mavnav
    profiles: [drone]
    command: ["gcs", "fly", "--vehicle", "mav0",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]

  trainer:
    <<: *mavnav
    profiles: [train]
    volumes: ["./runs:/app/runs"]
    command: ["gcs", "train", "--remote-workers", "4", "--pool", "lab", "--out", "runs/compose",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]

  worker:
    <<: *mavnav
    profiles: [train]
    deploy: { replicas: 4 }
    command: ["sim", "worker", "--pool", "lab",
              "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--no-multicast"]
