"""The access matrix of the slearn ACL: for each identity, key and operation, allowed or not.

Worked out from the generated ``access_control`` section alone (make_acl.py), the way the
router applies it: a session is matched by its user name or certificate CN to subjects,
subjects to policies, policies to rules; a rule covers a message when its key expression
includes the message's key (zenoh's own ``KeyExpr.includes``). An operation is allowed
only when every message it needs is allowed in the direction it travels. make_acl.py
writes the matrix into docs/security.md, and tests/test_acl_matrix.py tries every cell on
a real router.
"""

from __future__ import annotations

from slearn.shared import keys as K

# operation -> the (flow, message) pairs it needs on its key. A session's put and get are
# sent whether or not the session knows of a subscriber or queryable, so the ingress rule
# (and, for a get, the reply coming back) is what decides; a Publisher also waits to be
# told of a subscriber (egress declare_subscriber), which the generator grants with every
# put (``publishers_are_told``).
OPS: dict[str, tuple[tuple[str, str], ...]] = {
    "put": (("ingress", "put"),),
    "get": (("ingress", "query"), ("egress", "reply")),
    "subscribe": (("ingress", "declare_subscriber"), ("egress", "put")),
    "answer": (("ingress", "declare_queryable"), ("egress", "query"), ("ingress", "reply")),
    "token": (("ingress", "liveliness_token"),),
}
WHAT = {
    "put": "publish a sample on the key and have it delivered",
    "get": "query the key and receive the answer",
    "subscribe": "subscribe to the key and receive what is published on it",
    "answer": "declare a queryable on the key and answer the queries sent to it",
    "token": "hold a liveliness token on the key (be seen as alive there)",
}

# The rows and columns of the documented matrix: the default namespace, world w0 and
# another world (w1), planner p0, engine main.
WORLDS, PLANNER, ENGINE = ("w0", "w1"), "p0", K.DEFAULT_ENGINE
COLUMNS = ("world-w0", "planner-p0", "engine-main", "client", "operator", "router-link")


def matrix_keys(ns: str = K.DEFAULT_NAMESPACE) -> list[str]:
    """One concrete key of every kind in keys.py, for w0, w1, p0 and main."""
    out = [K.key(ns, t, w) for w in WORLDS for t in (K.WORLD_STATE, K.WORLD_COMMAND, K.WORLD_RESET, K.WORLD_INFO,
                                                       K.WORLD_ALIVE)]
    out += [K.key(ns, t, PLANNER) for t in (K.PLANNER_GOALS, K.PLANNER_PROGRESS, K.PLANNER_STATS, K.PLANNER_ALIVE)]
    out += [K.key(ns, t, ENGINE) for t in (K.ENGINE_INGEST, K.ENGINE_CHANGES, K.ENGINE_CURRICULUM, K.ENGINE_SINCE,
                                           K.ENGINE_MATCH, K.ENGINE_STATS, K.ENGINE_SNAPSHOT, K.ENGINE_ALIVE)]
    return out


def rules_of(section: dict, identity: str) -> list[dict]:
    """The allow rules that apply to a session logged in (or with a certificate) as ``identity``."""
    subjects = {s["id"] for s in section["subjects"]
                if identity in (s.get("usernames") or []) or identity in (s.get("cert_common_names") or [])}
    ids = {r for p in section["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return [r for r in section["rules"] if r["id"] in ids and r["permission"] == "allow"]


def allowed(section: dict, identity: str, key: str, op: str) -> bool:
    import zenoh

    assert section["default_permission"] == "deny" and all(r["permission"] == "allow" for r in section["rules"])
    rules = rules_of(section, identity)
    return all(any(flow in r["flows"] and message in r["messages"]
                   and any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in r["key_exprs"]) for r in rules)
               for flow, message in OPS[op])


def publishers_are_told(section: dict, identity: str, key: str) -> bool:
    """Whether a Publisher of ``identity`` on ``key`` learns of the subscribers there."""
    import zenoh

    return any("egress" in r["flows"] and "declare_subscriber" in r["messages"]
               and any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in r["key_exprs"])
               for r in rules_of(section, identity))


def matrix(section: dict, identities=COLUMNS, keys_=None) -> dict[tuple[str, str], tuple[str, ...]]:
    """(identity, key) -> the operations allowed, in OPS order."""
    return {(who, key): tuple(op for op in OPS if allowed(section, who, key, op))
            for who in identities for key in (keys_ or matrix_keys())}


def markdown(section: dict) -> str:
    """The matrix as the Markdown table that opens docs/security.md."""
    cells = matrix(section)
    prefix = f"{K.ROOT}/{K.DEFAULT_NAMESPACE}/"
    lines = ["| key (under `slearn/default/`) | " + " | ".join(f"`{c}`" for c in COLUMNS) + " |",
             "| --- |" + " --- |" * len(COLUMNS)]
    for key in matrix_keys():
        row = [", ".join(cells[(who, key)]) or "—" for who in COLUMNS]
        lines.append(f"| `{key[len(prefix):]}` | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- acl-matrix: generated by deploy/zenoh/acl/make_acl.py write -->", "<!-- acl-matrix end -->"


def with_matrix(doc: str, section: dict) -> str:
    """``doc`` with the text between the BEGIN and END markers replaced by the matrix."""
    head, rest = doc.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{markdown(section)}{END}{tail}"
