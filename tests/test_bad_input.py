"""Bad input on every key a service listens on: rejected, counted, logged; nothing changes.

For each key: malformed msgpack, an empty payload, a wrong schema version (99, and True,
which Python takes for 1), wrong types, a message type the key does not take and an
oversized payload. Queries get an error reply; publications are dropped. The service keeps serving
and the library keeps its version.
"""

from __future__ import annotations

import msgpack
import pytest
import zenoh

from slearn.services.world import describe_world
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout
from services_harness import local_cluster

WORLD = describe_world("planar")
LAYOUT = ChannelLayout.from_list(WORLD["layout"])


def bad_payloads(limit: int, valid: dict, wrong_types: dict) -> list[tuple[str, bytes]]:
    """(the error code expected, the payload) for each kind of bad input."""
    return [
        ("msgpack", b"\xc1\xff not msgpack"),
        ("msgpack", b""),
        ("version", msgpack.packb({**valid, "v": 99})),
        ("version", msgpack.packb({**valid, "v": True})),
        ("schema", S.pack({**valid, **wrong_types})),
        ("schema", S.pack({**valid, "t": "foo"})),
        ("size", S.pack({**valid, "pad": b"x" * (limit + 1)})),
    ]


def counted(payloads: list[tuple[str, bytes]], kind: str) -> dict[str, int]:
    """The error counters a service should show after rejecting ``payloads`` on ``kind``."""
    out: dict[str, int] = {}
    for code, _ in payloads:
        out[f"{kind}.{code}"] = out.get(f"{kind}.{code}", 0) + 1
    return out


def episode_msg(i: int) -> dict:
    states = [LAYOUT.sparse([3, 40 + i, 450]), LAYOUT.sparse([4, 41 + i, 460, LAYOUT.offset("goal")])]
    return {"t": "episode", "id": f"test:{i}", "worker": "tester", "progress": 0.0, "goal": True,
            "states": [S.encode_state(LAYOUT, s) for s in states], "commands": bytes([4, 4, 0]), "plans": []}


REPLY_LIMIT = {keys.ENGINE_INGEST: S.Limit.ACK, keys.ENGINE_MATCH: S.Limit.PLAN, keys.ENGINE_STATS: S.Limit.STATS,
               keys.ENGINE_SNAPSHOT: S.Limit.SNAPSHOT, keys.ENGINE_SINCE: S.Limit.CHANGES}


def query(services, topic: str, payload: bytes, engine_id: str = "main"):
    """One reply to a raw payload: ("ok" | "err", decoded map)."""
    for reply in services.client().session.get(keys.key(services.ns, topic, engine_id), payload=payload, timeout=5):
        if reply.ok is not None:
            return "ok", S.unpack(reply.ok.payload.to_bytes(), REPLY_LIMIT[topic])
        return "err", S.unpack(reply.err.payload.to_bytes(), S.Limit.ERROR)
    raise AssertionError(f"no reply on {topic}")


class Blocking:
    """Puts that wait for room instead of being dropped (zenoh drops puts under congestion)."""

    def __init__(self, session):
        self.session = session

    def put(self, key, payload):
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


@pytest.fixture
def services(tmp_path):
    s = local_cluster(tmp_path)
    yield s
    s.close()


ENGINE_CASES = {
    keys.ENGINE_INGEST: (S.Limit.EPISODE, episode_msg(99), {"states": "not a list"}),
    keys.ENGINE_MATCH: (S.Limit.MATCH, {"t": "match", "states": [S.encode_state(LAYOUT, LAYOUT.sparse([3, 40]))]},
                        {"states": [{"f": "packed", "d": b"short"}]}),
    keys.ENGINE_STATS: (S.Limit.REQUEST, {"t": "stats"}, {}),
    keys.ENGINE_SNAPSHOT: (S.Limit.REQUEST, {"t": "snapshot", "page": 0}, {"page": "first"}),
    keys.ENGINE_SINCE: (S.Limit.REQUEST, {"t": "since", "version": 0}, {"version": -5}),
}


def test_engine_rejects_bad_requests_and_keeps_its_library(services):
    engine = services.engine()
    client = services.client()
    services.wait(lambda: client.engine_stats(), 30, "the engine")
    kind, body = query(services, keys.ENGINE_INGEST, S.pack({"t": "batch", "episodes": [episode_msg(i) for i in range(3)]}))
    assert kind == "ok" and len(body["ids"]) == 3
    before = client.engine_stats()
    version = before["library"]["version"]
    assert version > 0
    expected = {}
    for topic, (limit, valid, wrong) in ENGINE_CASES.items():
        name = topic.split("/")[-1]
        for code, payload in bad_payloads(limit, valid, wrong):
            if topic == keys.ENGINE_STATS and payload == S.pack(valid):
                continue  # stats takes no other fields: nothing to get wrong
            kind, body = query(services, topic, payload)
            assert kind == "err" and body["t"] == "error" and body["code"] == code, (topic, code, body)
            expected[f"{name}.{code}"] = expected.get(f"{name}.{code}", 0) + 1
            if payload == b"":
                assert body["error"].startswith("empty payload")
            if b"foo" in payload:
                assert "unknown message type 'foo'" in body["error"], body
    # Inside a batch, a bad episode is rejected alone; the good one is applied.
    kind, body = query(services, keys.ENGINE_INGEST, S.pack({"t": "batch", "episodes": [
        {**episode_msg(7), "commands": b"\x00"}, episode_msg(8)]}))
    assert kind == "ok" and body["ids"] == ["test:8"] and body["rejected"][0][:2] == ["test:7", "schema"]
    expected["ingest.schema"] += 1
    after = client.engine_stats()
    assert after["errors"] == expected
    assert after["library"]["version"] > version  # only the good episode changed it
    assert after["library"]["episodes"] == before["library"]["episodes"] + 1
    assert engine.alive() and "rejected ingest request" in engine.log_text()


def test_world_rejects_bad_commands_and_resets(services):
    world = services.world("w0")
    client = services.client()
    services.wait(lambda: client.world_info("w0"), 30, "the world")
    session = Blocking(client.session)
    k = lambda topic: keys.key(services.ns, topic, "w0")  # noqa: E731
    session.put(k(keys.WORLD_RESET), S.pack({"t": "reset", "progress": 0.0}))
    services.wait(lambda: client.world_info("w0")["counts"]["resets"] == 1, 10, "a reset")
    seq = client.world_info("w0")["seq"]
    cases = {
        keys.WORLD_COMMAND: bad_payloads(S.Limit.COMMAND, {"t": "command", "seq": seq, "command": bytes([4, 4, 4])},
                                         {"command": bytes([4, 4, 99])}),
        keys.WORLD_RESET: bad_payloads(S.Limit.RESET, {"t": "reset", "progress": 10.0}, {"progress": 1000}),
    }
    for topic, payloads in cases.items():
        for _, payload in payloads:
            session.put(k(topic), payload)
    want = {**counted(cases[keys.WORLD_COMMAND], "command"), **counted(cases[keys.WORLD_RESET], "reset")}
    info = services.wait(lambda: (i := client.world_info("w0"))["errors"] == want and i, 10, "the errors counted")
    assert info["counts"]["moves"] == 0 and info["counts"]["resets"] == 1 and info["seq"] == seq
    # A stale command (wrong seq) is ignored and counted; the right one moves the world.
    session.put(k(keys.WORLD_COMMAND), S.pack({"t": "command", "seq": seq + 7, "command": bytes([4, 4, 4])}))
    session.put(k(keys.WORLD_COMMAND), S.pack({"t": "command", "seq": seq, "command": bytes([4, 4, 4])}))
    info = services.wait(lambda: (i := client.world_info("w0"))["counts"]["moves"] == 1 and i, 10, "one move")
    assert info["counts"]["stale_commands"] == 1
    assert world.alive() and "rejected command" in world.log_text()


def test_planner_rejects_bad_goals_states_and_changes(services):
    services.engine()
    client = services.client()
    services.wait(lambda: client.engine_stats(), 30, "the engine")
    query(services, keys.ENGINE_INGEST, S.pack({"t": "batch", "episodes": [episode_msg(i) for i in range(3)]}))
    planner = services.planner("p0", "w9")  # a world that never comes: the planner only listens
    st = services.wait(lambda: (s := client.planner_stats("p0"))["synced"] and s, 30, "the planner's replica")
    version, library = st["version"], st["library"]
    session = Blocking(client.session)
    ns = services.ns
    valid_goals = {"t": "goals", "goals": [{"kind": "channels", "active": [LAYOUT.offset("goal")]}]}
    bad_goals = bad_payloads(S.Limit.GOALS, valid_goals, {"goals": [{"kind": "channels", "active": [10**6]}]})
    for _, payload in bad_goals:
        session.put(keys.key(ns, keys.PLANNER_GOALS, "p0"), payload)
    state = {"t": "state", "world": "w9", "seq": 1, "episode": 1, "move": 0,
             "state": S.encode_state(LAYOUT, LAYOUT.sparse([1, 2])), "goal": False}
    bad_states = bad_payloads(S.Limit.STATE, state, {"seq": "one"})
    for _, payload in bad_states:
        session.put(keys.key(ns, keys.WORLD_STATE, "w9"), payload)
    changes = {"t": "changes", "from": version, "to": version + 1, "changes": [{"op": "remove", "id": 0}]}
    bad_changes = bad_payloads(S.Limit.CHANGES, changes, {"from": "x"})
    for _, payload in bad_changes:
        session.put(keys.key(ns, keys.ENGINE_CHANGES, "main"), payload)
    want = counted(bad_goals, "goals")
    # A state of a World this planner does not drive is dropped before its fields are read:
    # only the bad type among the schema cases is seen.
    want.update({**counted(bad_states, "state"), "state.schema": 1})
    st = services.wait(lambda: (s := client.planner_stats("p0"))["errors"] == want
                       and s["replica"]["bad"] == len(bad_changes) and s, 15, "the planner's error counts")
    assert st["version"] == version and st["library"] == library  # the replica did not move
    assert [g["active"] for g in st["goals"]] == [[LAYOUT.offset("goal")]]  # the default goal is still in force
    assert planner.alive() and "rejected goals" in planner.log_text()


@pytest.mark.parametrize("reply", [
    {"t": "changes", "to": 3, "changes": [], "library": "x"},  # no "from"
    {"t": "changes", "from": 0, "to": "3", "changes": [], "library": "x"},
    {"t": "changes", "from": 0, "to": 1, "changes": 7, "library": "x"},
])
def test_replica_counts_a_malformed_catch_up_reply_and_keeps_its_library(reply):
    from slearn.services.planner.replica import LibraryReplica

    replica = LibraryReplica(describe_world("planar"), session=None, ns="t")
    replica.library_id = "x"
    version = replica.library.version
    assert replica.apply_since(reply) == "failed"  # the blocking catch-up
    assert replica.apply_since_async(reply) is False  # the periodic one, through the inbox
    assert replica.counts["bad"] == 2 and replica.library.version == version and len(replica.library) == 0
