"""What a client written from docs/protocol.md alone may send, checked where it is received.

A goal claim the last state does not bear out, a plan of a sequence the library never held,
a missing or malformed ``worker`` or ``t``, a World reset without its progress, ``v`` sent as
True or 1.0, an empty payload, a message type a key does not take: each is refused with an
error that names it (answered where it was a query, counted by ``<topic>.<code>``), the
service stays up, and the library is what it was. The Engine's own checks run in-process;
the rest against real services (a router, an Engine and Worlds as processes).
"""

from __future__ import annotations

import msgpack
import pytest
import zenoh

from slearn.services.engine.engine import Engine, EngineConfig
from slearn.services.world import describe_world
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout
from slearn.shared.library import LibraryConfig
from test_bad_input import Blocking, query, services  # noqa: F401 (services: the cluster fixture)

WORLD = describe_world("planar")
LAYOUT = ChannelLayout.from_list(WORLD["layout"])
GOAL = LAYOUT.offset("goal")
START, MID, END = LAYOUT.sparse([3, 40, 450]), LAYOUT.sparse([3, 41, 452]), LAYOUT.sparse([4, 41, 460, GOAL])


def episode(i: int = 0, states=(START, MID, END), goal: bool = True, **extra) -> dict:
    """A valid planar episode (the default ends at the goal flag); ``extra`` overrides fields."""
    return {"t": "episode", "id": f"client:{i}", "worker": "w0", "progress": 0.0, "goal": goal,
            "states": [S.encode_state(LAYOUT, s) for s in states], "commands": bytes([4, 4, 0] * (len(states) - 1)),
            "plans": [], **extra}


def ingest(engine: Engine, msg: dict | bytes) -> tuple[str, dict]:
    replies, _ = engine.ingest_batch([msg if isinstance(msg, bytes) else S.pack(msg)])
    return ("err" if S.is_error(replies[0]) else "ok"), S.unpack(replies[0], S.Limit.ACK)


def library_state(engine: Engine) -> tuple:
    """Everything a bad request must leave as it was: the library's pages, figures and version."""
    page = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 0})), S.Limit.SNAPSHOT)
    return page["version"], page["next_id"], page["sequences"], engine.library.stats(), len(engine.seen)


@pytest.fixture
def engine():
    e = Engine(WORLD, EngineConfig(data_dir=None, library=LibraryConfig(weaken=1.0)))
    kind, ack = ingest(e, episode(0))  # sequence 0: START MID END, two commands
    assert kind == "ok" and ack["ids"] == ["client:0"] and len(e.library) == 1
    return e


def test_only_the_integers_1_and_2_are_versions_read_and_2_is_sent():
    for v in (True, 1.0, "1", None, 0, 3, 2.0):
        with pytest.raises(S.ProtocolError) as e:
            S.unpack(msgpack.packb({"v": v, "t": "stats"}), S.Limit.REQUEST)
        assert e.value.code == "version" and "is not one of the integers 1-2" in e.value.message
    for v in (1, 2):
        assert S.unpack(msgpack.packb({"v": v, "t": "stats"}), S.Limit.REQUEST, "stats")["t"] == "stats"
    assert msgpack.unpackb(S.pack({"t": "stats"}))["v"] == 2


ENGINE_REQUESTS = {"ingest": ("episode", "batch"), "match": ("match",), "stats": ("stats",),
                   "snapshot": ("snapshot",), "since": ("since",)}


def engine_answer(engine: Engine, kind: str, payload: bytes) -> dict:
    reply = engine.ingest_batch([payload])[0][0] if kind == "ingest" else getattr(engine, kind)(payload)
    assert S.is_error(reply)
    return S.unpack(reply, S.Limit.ERROR)


def test_empty_payloads_and_unknown_types_are_named_on_every_engine_request(engine):
    before = library_state(engine)
    for kind, types in ENGINE_REQUESTS.items():
        err = engine_answer(engine, kind, b"")
        assert (err["code"], err["error"].split(" (")[0]) == ("msgpack", "empty payload"), err
        err = engine_answer(engine, kind, S.pack({"t": "foo"}))
        assert err["code"] == "schema" and err["error"].startswith("unknown message type 'foo'")
        assert all(repr(t) in err["error"] for t in types), err
        err = engine_answer(engine, kind, S.pack({"version": 0, "page": 0, "states": []}))
        assert err["code"] == "schema" and err["error"].startswith("missing field 't'"), err
    assert library_state(engine) == before
    assert {k: v for k, v in engine.errors.items()} == {f"{k}.{c}": n for k in ENGINE_REQUESTS
                                                        for c, n in (("msgpack", 1), ("schema", 2))}


UNIT = [{"kind": "state", "state": [3, 41, 452], "threshold": 0.99, "name": "mid"}]
"""A goal the episode may name: the state MID."""

REFUSED = {
    "goal claimed, flag off": (episode(1, (START, MID)), "goal is true but the last state satisfies none"),
    "goal denied, flag on": (episode(1, goal=False), "goal is false but the last state satisfies the goals"),
    "goal claimed without a move": (episode(1, (END,), commands=b""), "made no move"),
    "goal claimed, named goal not met": (episode(1, goals=UNIT), "satisfies none of the goals in force"),
    "named goals malformed": (episode(1, goals=[{"kind": "nope"}]), "goals:"),
    "worker missing": ({k: v for k, v in episode(1).items() if k != "worker"}, "missing field 'worker'"),
    "worker empty": (episode(1, worker=""), "worker must be 1-64 characters"),
    "worker with a space": (episode(1, worker="w 0"), "worker must be 1-64 characters"),
    "worker too long": (episode(1, worker="w" * 65), "worker must be 1-64 characters"),
    "worker not a string": (episode(1, worker=7), "field 'worker' must be"),
    "id too long": (episode(1, id="x" * 201), "episode id must be 1-200 characters"),
    "t missing": ({k: v for k, v in episode(1).items() if k != "t"}, "missing field 't'"),
    "t another type": (episode(1, t="match"), "unknown message type 'match'"),
    "plan of a sequence never held": (episode(1, plans=[[57, 0, 0, 2, 2, True]]), "never held"),
    "plan past its sequence's end": (episode(1, plans=[[0, 1, 0, 2, 2, True]]), "runs past the 2 commands"),
}


@pytest.mark.parametrize("name", REFUSED)
def test_a_bad_episode_is_refused_alone_and_the_library_keeps_its_state(engine, name):
    bad, why = REFUSED[name]
    before = library_state(engine)
    kind, err = ingest(engine, bad)
    assert kind == "err" and err["code"] == "schema" and why in err["error"], err
    assert library_state(engine) == before
    # In a batch it is refused alone; the good episode beside it is applied.
    kind, ack = ingest(engine, {"t": "batch", "episodes": [bad, episode(2, (START, LAYOUT.sparse([5, 42, GOAL])))]})
    assert kind == "ok" and ack["ids"] == ["client:2"], ack
    assert ack["rejected"][0][1] == "schema" and why in ack["rejected"][0][2]
    assert engine.errors == {"ingest.schema": 2}
    assert engine.library.version > before[0] and engine.library.counters.episodes == 2


def test_honest_claims_are_taken(engine):
    # Goals the episode names stand in for the goal flag: MID ends it in the goal, END does not.
    kind, ack = ingest(engine, episode(3, (START, MID), goals=UNIT))
    assert kind == "ok" and ack["ids"] == ["client:3"]
    kind, ack = ingest(engine, episode(4, (START, LAYOUT.sparse([9, 49, 459])), goal=False))
    assert kind == "ok" and ack["ids"] == ["client:4"]
    assert engine.library.counters.appended_success == 2  # client:0 and client:3
    # A plan of a sequence the library holds counts; one of a sequence removed since is stale news.
    kind, ack = ingest(engine, episode(5, (START, MID), goal=False, plans=[[0, 0, 0, 2, 1, False]]))
    assert kind == "ok" and 0 not in engine.library.sequences  # weakened away (weaken 1.0)
    kind, ack = ingest(engine, episode(6, (START, MID), goal=False, plans=[[0, 0, 0, 2, 1, False]]))
    assert kind == "ok" and ack["ids"] == ["client:6"] and engine.library.counters.stale_outcomes == 1
    assert engine.errors == {}


def test_a_snapshot_page_past_the_last_is_an_error(engine):
    first = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 0})), S.Limit.SNAPSHOT)
    assert first["pages"] == 1
    reply = engine.snapshot(S.pack({"t": "snapshot", "page": 1, "version": first["version"]}))
    err = S.unpack(reply, S.Limit.ERROR)
    assert S.is_error(reply) and err["code"] == "schema" and "past the last page" in err["error"]
    # A page of an older frozen version is answered "stale", not an error: start again at page 0.
    ingest(engine, episode(7, (START, LAYOUT.sparse([6, 43, GOAL]))))
    engine.snapshot(S.pack({"t": "snapshot", "page": 0}))
    stale = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 0, "version": first["version"]})),
                     S.Limit.SNAPSHOT)
    assert stale["stale"] is True and stale["version"] == engine.library.version
    assert engine.errors == {"snapshot.schema": 1}


# -- real services -----------------------------------------------------------------------


def test_the_engine_service_refuses_false_claims_and_keeps_its_library(services):
    engine = services.engine()
    client = services.client()
    kind, ack = query(services, keys.ENGINE_INGEST, S.pack(episode(0)))
    assert kind == "ok" and ack["ids"] == ["client:0"]
    before, stats0 = client.snapshot(), client.engine_stats()
    for name, (bad, why) in REFUSED.items():
        kind, err = query(services, keys.ENGINE_INGEST, S.pack(bad))
        assert kind == "err" and err["code"] == "schema" and why in err["error"], (name, err)
    kind, err = query(services, keys.ENGINE_SNAPSHOT, S.pack({"t": "snapshot", "page": 5}))
    assert kind == "err" and "past the last page" in err["error"]
    after, stats1 = client.snapshot(), client.engine_stats()
    assert after == before and stats1["library"] == stats0["library"]
    assert stats1["errors"] == {"ingest.schema": len(REFUSED), "snapshot.schema": 1}
    assert engine.alive() and "never held" in engine.log_text()


def test_the_world_takes_a_reset_only_with_its_type_and_progress(services):
    world = services.world("w0")
    client = services.client()
    session = Blocking(client.session)
    reset_key = keys.key(services.ns, keys.WORLD_RESET, "w0")
    for bad in ({"progress": 5.0}, {"t": "foo", "progress": 5.0}, {"t": "command", "progress": 5.0},
                {"t": "reset"}, {"t": "reset", "progress": None}, {"t": "reset", "progress": True}):
        session.put(reset_key, S.pack(bad))
    info = services.wait(lambda: (i := client.world_info("w0"))["errors"].get("reset.schema") == 6 and i, 15,
                         "six resets refused")
    assert info["counts"]["resets"] == 0 and info["seq"] == 0 and info["episode"] == 0
    session.put(reset_key, S.pack({"t": "reset", "progress": 5.0}))
    info = services.wait(lambda: (i := client.world_info("w0"))["counts"]["resets"] == 1 and i, 15, "one reset")
    assert info["errors"] == {"reset.schema": 6} and world.alive()
    log = world.log_text()
    assert "unknown message type 'foo'" in log and "missing field 'progress'" in log and "missing field 't'" in log


def test_a_world_whose_info_is_over_the_limit_answers_an_error(services, tmp_path):
    settings = tmp_path / "huge.toml"
    settings.write_text("[world]\nn_magnitudes = 3001\n")  # 3 x 3001 step sizes: over 64 KiB of info
    world = services.world("w1", "--settings", str(settings), wait=False)
    services.wait(lambda: "up" in world.log_text(), 60, "the world to start")
    key = keys.key(services.ns, keys.WORLD_INFO, "w1")

    def answer():
        for reply in services.session.get(key, timeout=5):
            return reply
        return None

    reply = services.wait(answer, 15, "an answer to info")
    assert reply.ok is None
    err = S.unpack(reply.err.payload.to_bytes(), S.Limit.ERROR)
    assert err["code"] == "internal" and f"over the limit of {S.Limit.INFO}" in err["error"]
    assert world.alive()


def test_the_state_marks_a_held_command(services, tmp_path):
    """An arm World careless at every chance holds every other command: the state after a
    held command is marked and unchanged, and ``move`` counts it."""
    settings = tmp_path / "careless.toml"
    settings.write_text("[world]\ncareless_rate = 1.0\n")
    services.world("w2", "--settings", str(settings), world="arm")
    session = services.session
    states = session.declare_subscriber(keys.key(services.ns, keys.WORLD_STATE, "w2"), zenoh.handlers.FifoChannel(64))
    try:
        put = Blocking(session).put
        put(keys.key(services.ns, keys.WORLD_RESET, "w2"), S.pack({"t": "reset", "progress": 0.0}))
        seen = []
        for _ in range(5):
            st = S.unpack(states.recv().payload.to_bytes(), S.Limit.STATE)
            seen.append(st)
            put(keys.key(services.ns, keys.WORLD_COMMAND, "w2"),
                S.pack({"t": "command", "seq": st["seq"], "command": bytes([20] * 7)}))
    finally:
        states.undeclare()
    assert [s["held"] for s in seen] == [False, True, False, True, False]
    assert [s["move"] for s in seen] == [0, 1, 2, 3, 4]
    assert seen[1]["state"] == seen[0]["state"] and seen[3]["state"] == seen[2]["state"]
    assert seen[2]["state"] != seen[1]["state"]


def test_a_planners_honest_episodes_pass_the_checks(services):
    """A real Planner's episodes (with the goals it judged them by) are all taken."""
    services.engine()
    services.world("w0")
    services.planner("p0", "w0")
    client = services.client()
    st = services.wait(lambda: (s := client.engine_stats())["requests"]["episodes"] >= 30
                       and s["library"]["appended_success"] >= 1 and s, 180, "30 episodes, one a success, ingested")
    assert not [k for k in st["errors"] if k.startswith("ingest.")], st["errors"]
