"""The Engine without Zenoh: ingest, journal recovery, retries, catch-up and snapshot pages."""

import numpy as np

from slearn.services.engine.engine import Engine, EngineConfig
from slearn.services.world import describe_world
from slearn.shared import schemas as S
from slearn.shared.channels import ChannelLayout

WORLD = describe_world("planar")
LAYOUT = ChannelLayout.from_list(WORLD["layout"])
GOAL = LAYOUT.offset("goal")


def episode(i: int, moves: int = 2, goal: bool = True) -> dict:
    states = [LAYOUT.sparse([3 + k, 40 + i, 450 + k]) for k in range(moves)]
    states.append(LAYOUT.sparse([4, 41 + i, 460] + ([GOAL] if goal else [])))
    return {"t": "episode", "id": f"t:{i}:{moves}", "worker": "w0", "progress": 0.0, "goal": goal,
            "states": [S.encode_state(LAYOUT, s) for s in states], "commands": bytes([4, 4, 0] * moves), "plans": []}


def ingest(engine, *eps):
    replies, pub = engine.ingest_batch([S.pack({"t": "batch", "episodes": list(eps)})])
    return S.unpack(replies[0], S.Limit.ACK), pub


def test_careless_episodes_up_to_twice_max_moves_are_accepted(tmp_path):
    engine = Engine(WORLD, EngineConfig(data_dir=None))
    ack, _ = ingest(engine, episode(1, moves=2 * WORLD["max_moves"]))
    assert ack["ids"] == ["t:1:20"]
    ack, _ = ingest(engine, episode(2, moves=2 * WORLD["max_moves"] + 1))
    assert ack["ids"] == [] and ack["rejected"][0][1] == "schema"


def test_restart_recovers_every_acknowledged_episode(tmp_path):
    cfg = EngineConfig(data_dir=str(tmp_path), snapshot_every=3)
    engine = Engine(WORLD, cfg)
    for i in range(7):  # two snapshots and a journal tail
        ack, pub = ingest(engine, episode(i))
        assert ack["ids"] == [f"t:{i}:2"] and pub is not None
    state = (engine.library.version, engine.library.next_id, len(engine.library), engine.library_id)
    # No close(): as if killed. The journal holds what the snapshots do not.
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path), snapshot_every=3))
    assert (again.library.version, again.library.next_id, len(again.library), again.library_id) == state
    # A retried episode is a duplicate, not a second copy.
    ack, pub = ingest(again, episode(6))
    assert ack["ids"] == [] and ack["duplicates"] == ["t:6:2"] and pub is None
    # A torn last record is cut off; everything before it survives.
    segment = sorted(tmp_path.glob("journal-*.log"))[-1]
    ingest(again, episode(8))
    with open(segment, "ab") as f:
        f.write(b"\x10\x00\x00\x00garbage")
    third = Engine(WORLD, EngineConfig(data_dir=str(tmp_path)))
    assert third.library.version == again.library.version


def test_since_and_snapshot_pages_rebuild_the_library():
    from slearn.shared.library import SequenceLibrary

    engine = Engine(WORLD, EngineConfig(data_dir=None, snapshot_page=2))
    for i in range(5):
        ingest(engine, episode(i))
    first = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 0})), S.Limit.SNAPSHOT)
    assert first["pages"] == 3
    version = first["version"]
    seqs = list(first["sequences"])
    ingest(engine, episode(9))  # the library moves on while a replica pages
    for page in (1, 2):
        seqs += S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": page, "version": version})),
                         S.Limit.SNAPSHOT)["sequences"]
    replica = SequenceLibrary.from_snapshot(S.decode_snapshot({**first, "sequences": seqs}, LAYOUT, 3, WORLD["n_magnitudes"]),
                                            LAYOUT.size)
    assert replica.version == version
    since = S.unpack(engine.since(S.pack({"t": "since", "version": version})), S.Limit.CHANGES)
    assert since["from"] == version and not since["more"]
    for enc in since["changes"]:
        replica.apply(S.decode_change(enc, LAYOUT, 3, WORLD["n_magnitudes"]))
    assert replica.version == engine.library.version and len(replica) == len(engine.library)
    for r in range(engine.library.index.n_rows):
        q = engine.library.state(r)
        assert len(replica.index.query(q)) == len(engine.library.index.query(q))
    # A version from the future is an error; an old page of a re-frozen copy is stale.
    assert S.is_error(engine.since(S.pack({"t": "since", "version": 10**6})))
    engine.snapshot(S.pack({"t": "snapshot", "page": 0}))
    stale = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 1, "version": version})), S.Limit.SNAPSHOT)
    assert stale["stale"] is True


def test_match_answers_a_plan_for_a_stored_state():
    engine = Engine(WORLD, EngineConfig(data_dir=None))
    ingest(engine, episode(1))
    start = LAYOUT.sparse([3, 41, 450])
    reply = S.unpack(engine.match(S.pack({"t": "match", "states": [S.encode_state(LAYOUT, start)]})), S.Limit.PLAN)
    plan = reply["plan"]
    assert plan["expected"] == 2 and plan["offset"] == 0
    assert np.frombuffer(plan["commands"], np.uint8).tolist() == [4, 4, 0, 4, 4, 0]
    other = S.unpack(engine.match(S.pack({"t": "match", "states": [S.encode_state(LAYOUT, LAYOUT.sparse([300]))]})),
                     S.Limit.PLAN)
    assert other["plan"] is None and other["candidates"] == 0


def test_the_largest_answers_fit_the_limits_their_askers_check():
    """A full batch of long ids, half acknowledged and half rejected, fits an acknowledgement's
    limit but not a request's (which acknowledgements were once parsed at); stats fit theirs."""
    from slearn.services.engine.engine import MAX_BATCH_EPISODES

    engine = Engine(WORLD, EngineConfig(data_dir=None))
    half = MAX_BATCH_EPISODES // 2
    eps = [{**episode(i), "id": f"{i:04d}" + "x" * 196} for i in range(half)]
    eps += [{**episode(i), "id": f"{i:04d}" + "y" * 196, "commands": b"\x00"} for i in range(half)]
    replies, _ = engine.ingest_batch([S.pack({"t": "batch", "episodes": eps})])
    ack = S.unpack(replies[0], S.Limit.ACK)
    assert len(ack["ids"]) == len(ack["rejected"]) == half
    assert len(replies[0]) > S.Limit.REQUEST  # what acks were once held to
    stats = engine.stats(S.pack({"t": "stats"}))
    assert S.unpack(stats, S.Limit.STATS)["engine"] == "main"
