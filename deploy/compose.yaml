# slearn on one Docker host, authenticated: one router (TLS, a password per identity and
# the ACL: deploy/zenoh/acl/router-acl.json5), one engine (its library on a volume), one
# planner and two worlds. Each service gets its own identity's file and nothing else.
#
#     python deploy/zenoh/acl/make_acl.py secrets deploy/secrets --router-names router,<host name>,<host address>
#     docker compose -f deploy/compose.yaml up -d --build
#     docker compose -f deploy/compose.yaml logs -f planner
#
# The first command makes the certificates and passwords in deploy/secrets (never
# committed, never in the image); run it again to renew them. Services reach the router by
# its service name, `router`, over TLS. Port 7447 is published so that processes on other
# machines (more worlds, a planner, `slearn status`) can join with their identity's config
# and `--connect tls/<this host>:7447` (docs/deploy.md); nothing joins without one.
# More worlds: copy the world-w1 service and its secret as world-w2, ... (make_acl.py
# provisions w0..w7; more with --worlds).
# (No docker engine runs on the development machine: tests/test_deploy_files.py checks
# this file by parsing it against the CLI, the zenoh configs and make_acl.py's secrets.)
name: slearn

services:
  router:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["router", "--config", "/etc/slearn/zenoh/acl/router-acl.json5"]
    ports: ["7447:7447"]
    secrets:
      - {source: ca, target: /etc/slearn/tls/ca.pem}
      - {source: router-cert, target: /etc/slearn/tls/router.pem}
      - {source: router-key, target: /etc/slearn/tls/router-key.pem}
      - {source: users, target: /etc/slearn/auth/users.txt}
    restart: unless-stopped

  engine:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["engine", "--config", "/etc/slearn/auth/engine-main.json5", "--world", "arm",
              "--data", "/var/lib/slearn/engine"]
    secrets:
      - {source: ca, target: /etc/slearn/tls/ca.pem}
      - {source: engine-main, target: /etc/slearn/auth/engine-main.json5}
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
    command: ["planner", "--config", "/etc/slearn/auth/planner-p0.json5", "--world", "arm",
              "--id", "p0", "--worlds", "all"]
    secrets:
      - {source: ca, target: /etc/slearn/tls/ca.pem}
      - {source: planner-p0, target: /etc/slearn/auth/planner-p0.json5}
    depends_on: ["router", "engine"]
    restart: unless-stopped

  # Under the ACL a world may only use the keys of its own id: world-w0 runs `--id w0`.
  world-w0:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["world", "--config", "/etc/slearn/auth/world-w0.json5", "--world", "arm", "--id", "w0"]
    secrets:
      - {source: ca, target: /etc/slearn/tls/ca.pem}
      - {source: world-w0, target: /etc/slearn/auth/world-w0.json5}
    depends_on: ["router"]
    restart: unless-stopped

  world-w1:
    build: {context: "..", dockerfile: "deploy/Dockerfile"}
    image: "slearn:latest"
    command: ["world", "--config", "/etc/slearn/auth/world-w1.json5", "--world", "arm", "--id", "w1"]
    secrets:
      - {source: ca, target: /etc/slearn/tls/ca.pem}
      - {source: world-w1, target: /etc/slearn/auth/world-w1.json5}
    depends_on: ["router"]
    restart: unless-stopped

# Files of `make_acl.py secrets deploy/secrets`. Compose mounts each file with its mode on
# the host (it cannot change it), so they are readable by the image's user inside a folder
# that only its owner may enter (0700).
secrets:
  ca: {file: ./secrets/tls/ca.pem}
  router-cert: {file: ./secrets/tls/router.pem}
  router-key: {file: ./secrets/tls/router-key.pem}
  users: {file: ./secrets/auth/users.txt}
  engine-main: {file: ./secrets/auth/engine-main.json5}
  planner-p0: {file: ./secrets/auth/planner-p0.json5}
  world-w0: {file: ./secrets/auth/world-w0.json5}
  world-w1: {file: ./secrets/auth/world-w1.json5}

volumes:
  # The engine's journal and snapshots: back this up, or move it (docs/deploy.md).
  library: {}
