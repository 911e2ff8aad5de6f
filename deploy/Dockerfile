# The slearn image: one image for every part (router, engine, planner, world, clients);
# the container's command picks the service, e.g. `router --config /etc/slearn/zenoh/acl/router-acl.json5`.
#
#     docker build -f deploy/Dockerfile -t slearn:latest .        # from the repository root
#
# deploy/compose.yaml and deploy/k8s/ run it. The zenoh configs of deploy/zenoh are in
# /etc/slearn/zenoh; certificates (/etc/slearn/tls) and each process's own identity
# (/etc/slearn/auth), from `make_acl.py secrets`, are mounted at run time, never built in.
# (No docker engine runs on the development machine: tests/test_deploy_files.py checks this
# file by parsing it.)

# -- build: wheels for slearn and everything it needs (a compiler for any sdist) ------------
FROM python:3.11-slim AS build
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

# -- run -----------------------------------------------------------------------------------
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/tmp/numba
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir --no-index --find-links /wheels slearn \
    && rm -rf /wheels \
    && groupadd --system --gid 10001 slearn \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/slearn --shell /usr/sbin/nologin slearn \
    && mkdir -p /var/lib/slearn/engine /etc/slearn/tls /etc/slearn/auth \
    && chown -R slearn:slearn /var/lib/slearn
COPY deploy/zenoh /etc/slearn/zenoh
# Every setting with its default: `--settings /etc/slearn/slearn.toml` (copy and edit it).
COPY deploy/slearn.toml /etc/slearn/slearn.toml
# The engine's library (journal and snapshots) lives here: mount a volume on it.
WORKDIR /var/lib/slearn
USER 10001:10001
# The router's port (deploy/zenoh/acl/router-acl.json5).
EXPOSE 7447
ENTRYPOINT ["slearn"]
CMD ["--help"]
