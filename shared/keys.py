"""Every Zenoh key expression of the system, in one place (docs/protocol.md documents each).

Layout: ``slearn/<namespace>/<part>/<id>/<topic>``. The namespace (default ``default``)
fences experiments apart on one router, so an ACL can separate them too.
"""

from __future__ import annotations

import re

ROOT = "slearn"
DEFAULT_NAMESPACE = "default"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

# World <-> Planner, the hot path.
WORLD_STATE = "world/{id}/state"  # World publishes each state
WORLD_COMMAND = "world/{id}/command"  # Planner publishes the command for that state
WORLD_RESET = "world/{id}/reset"  # Planner asks for a new task (progress p, faults)
WORLD_INFO = "world/{id}/info"  # queryable: layout and command space
WORLD_ALIVE = "world/{id}/alive"  # liveliness token
# Planner.
PLANNER_GOALS = "planner/{id}/goals"  # anyone: replace or extend the goals
PLANNER_PROGRESS = "planner/{id}/progress"  # Planner publishes p, moves, success per world
PLANNER_STATS = "planner/{id}/stats"  # queryable
PLANNER_ALIVE = "planner/{id}/alive"
# Engine.
ENGINE_INGEST = "engine/{id}/ingest"  # queryable: an episode in, an acknowledgement out
ENGINE_CHANGES = "engine/{id}/changes"  # Engine publishes library changes
ENGINE_CURRICULUM = "engine/{id}/curriculum"  # Engine publishes the pool's p (Eq. 2 over every World)
ENGINE_SINCE = "engine/{id}/since"  # queryable: changes after a version (replica catch-up)
ENGINE_MATCH = "engine/{id}/match"  # queryable: state(s) and goals in, a plan out
ENGINE_STATS = "engine/{id}/stats"  # queryable
ENGINE_SNAPSHOT = "engine/{id}/snapshot"  # queryable: the whole library, in pages
ENGINE_ALIVE = "engine/{id}/alive"

DEFAULT_ENGINE = "main"


def check_id(value: str, what: str = "id") -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{what} must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}")
    return value


def key(namespace: str, topic: str, id: str = "*") -> str:
    """The full key of ``topic`` (one of the constants above) for a part ``id`` (or ``*``)."""
    check_id(namespace, "namespace")
    if id != "*":
        check_id(id)
    return f"{ROOT}/{namespace}/{topic.format(id=id)}"


def id_of(key_expr: str) -> str:
    """The part id inside a full key (``slearn/ns/world/w3/state`` -> ``w3``)."""
    parts = str(key_expr).split("/")
    if len(parts) < 5 or parts[0] != ROOT:
        raise ValueError(f"not a slearn key: {key_expr}")
    return parts[3]
