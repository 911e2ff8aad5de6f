# slearn on one Docker host: one router, one engine (its library on a volume), one planner
# and a scalable pool of worlds.
#
#     docker compose -f deploy/compose.yaml up -d --build
#     docker compose -f deploy/compose.yaml up -d --scale world=8     # more workers
#     docker compose -f deploy/compose.yaml logs -f planner
#
# Services reach the router by its service name, `router` (deploy/zenoh/client.json5);
# port 7447 is published so that processes on other machines (more worlds, a planner,
# `slearn status`) can join with `--connect tcp/<this host>:7447` (docs/deploy.md).
# This file runs the plain-TCP configs; docs/security.md shows the TLS/ACL variant.
# (No docker engine runs on the development machine: tests/test_deploy_files.py checks
# this file by parsing it against the CLI and the zenoh configs.)
name: slearn

services:
  router:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["router", "--config", "/etc/slearn/zenoh/router.json5"]
    ports: ["7447:7447"]
    restart: unless-stopped

  engine:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["engine", "--config", "/etc/slearn/zenoh/client.json5", "--world", "arm",
              "--data", "/var/lib/slearn/engine"]
    volumes:
      - "library:/var/lib/slearn/engine"
    depends_on: ["router"]
    restart: unless-stopped
    # On SIGTERM the engine writes a snapshot of the library before it exits.
    stop_grace_period: 60s
    # One engine only: it is the library's single writer.
    deploy:
      replicas: 1

  planner:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["planner", "--config", "/etc/slearn/zenoh/client.json5", "--world", "arm",
              "--id", "p0", "--worlds", "all"]
    depends_on: ["router", "engine"]
    restart: unless-stopped

  world:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    # Each replica names itself after its container (a unique host name): w-<container id>.
    entrypoint: ["sh", "-c", "exec slearn world --config /etc/slearn/zenoh/client.json5 --world arm --id \"w-$$(hostname)\""]
    depends_on: ["router"]
    restart: unless-stopped
    deploy:
      replicas: 2

volumes:
  # The engine's journal and snapshots: back this up, or move it (docs/deploy.md).
  library: {}
