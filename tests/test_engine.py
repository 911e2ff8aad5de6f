"""The Engine without Zenoh: ingest, journal recovery, damage, a full disk, catch-up and snapshot
pages; and, with an isolated Zenoh session, which thread of the Engine service reads its library.

Every recovery is the Engine's own (a new Engine on the folder, or on a copy of it), and
every test that damages a file checks that nothing acknowledged is lost beyond what the
damage destroyed, and that nothing damaged is loaded.
"""

import os
import threading

import numpy as np
import pytest

from slearn.services.engine.engine import Engine, EngineConfig
from slearn.services.engine.frames import snapshot_verifies
from slearn.shared import schemas as S
from storage_helpers import LAYOUT, WORLD, episode, fill, flip, ingest, offline, record_spans, small_disk


def since(engine, version, epoch=None):
    msg = {"t": "since", "version": version, **({"epoch": epoch} if epoch else {})}
    return S.unpack(engine.since(S.pack(msg)), S.Limit.CHANGES)


def test_careless_episodes_up_to_twice_max_moves_are_accepted(tmp_path):
    engine = Engine(WORLD, EngineConfig(data_dir=None))
    ack, _ = ingest(engine, episode(1, moves=2 * WORLD["max_moves"]))
    assert ack["ids"] == ["t:1:20"]
    ack, _ = ingest(engine, episode(2, moves=2 * WORLD["max_moves"] + 1))
    assert ack["ids"] == [] and ack["rejected"][0][1] == "schema"


def test_restart_recovers_every_acknowledged_episode_and_keeps_the_epoch_chain(tmp_path):
    cfg = EngineConfig(data_dir=str(tmp_path), snapshot_every=3)
    engine = Engine(WORLD, cfg)
    for i in range(7):  # two snapshots and a journal tail
        ack, pub = ingest(engine, episode(i))
        assert ack["ids"] == [f"t:{i}:2"] and pub is not None
    state = (engine.library.version, engine.library.next_id, len(engine.library), engine.library_id)
    epoch = engine.epochs.current
    engine.close(save=False)  # as if killed: the journal holds what the snapshots do not
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path), snapshot_every=3))
    assert (again.library.version, again.library.next_id, len(again.library), again.library_id) == state
    assert again.epochs.current != epoch and again.storage.status["lost_records"] == 0
    # A replica of the old epoch holds a prefix of this history: it catches up, it does not reload.
    reply = since(again, state[0], epoch)
    assert not reply.get("snapshot_needed") and reply["epoch"] == again.epochs.current
    # A retried episode is a duplicate, not a second copy.
    ack, pub = ingest(again, episode(6))
    assert ack["ids"] == [] and ack["duplicates"] == ["t:6:2"] and pub is None
    again.close(save=False)
    assert Engine(WORLD, EngineConfig(data_dir=str(tmp_path))).library.version == state[0]


def test_a_snapshot_waits_for_as_much_journal_as_the_last_snapshot(tmp_path):
    """Snapshots write the whole library: by default one is due only when the journal written
    since the last is as large as it, so their cost stays in proportion to the journal."""
    engines = {ratio: Engine(WORLD, EngineConfig(data_dir=str(tmp_path / str(ratio)), snapshot_every=3,
                                                 snapshot_journal_ratio=ratio)) for ratio in (0.0, 1.0)}
    taken = {ratio: [] for ratio in engines}
    for ratio, engine in engines.items():
        def spy(engine=engine, taken=taken[ratio], write=engine.write_snapshot):
            j = engine.storage.journal
            taken.append((j.bytes_since_snapshot, j.snapshot_bytes))
            return write()
        engine.write_snapshot = spy
    for i in range(60):
        for engine in engines.values():
            ingest(engine, episode(i))
    assert len(taken[0.0]) >= 15  # every 3 records
    assert 2 <= len(taken[1.0]) < len(taken[0.0]) / 2
    assert all(since >= size for since, size in taken[1.0])  # the journal had caught up each time
    assert any(since < size for since, size in taken[0.0])
    engine = engines[1.0]
    on_disk = engine.storage.journal.bytes_since_snapshot
    assert on_disk > 0
    for e in engines.values():
        e.close(save=False)
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path / "1.0"), snapshot_every=3))
    assert again.storage.journal.bytes_since_snapshot >= on_disk  # a restart counts the journal it read
    again.close(save=False)


def test_a_second_engine_on_the_same_folder_refuses(tmp_path):
    engine = Engine(WORLD, EngineConfig(data_dir=str(tmp_path)))
    with pytest.raises(SystemExit, match="in use by another engine"):
        Engine(WORLD, EngineConfig(data_dir=str(tmp_path)))
    engine.close()


def journal_of(tmp_path, n: int):
    """An engine folder whose newest segment holds ``n`` acknowledged episodes, one record each."""
    engine = Engine(WORLD, EngineConfig(data_dir=str(tmp_path / "data"), snapshot_every=10**9))
    versions = []
    for i in range(n):
        ack, _ = ingest(engine, episode(i))
        assert ack["ids"] == [f"t:{i}:2"]
        versions.append(engine.library.version)
    epoch = engine.epochs.current
    engine.close(save=False)
    segment = sorted((tmp_path / "data").glob("journal-*.wal"))[-1]
    return segment, versions, epoch


def test_an_unfinished_last_record_is_a_torn_tail_not_a_loss(tmp_path):
    segment, versions, _ = journal_of(tmp_path, 5)
    start, end, rec = record_spans(segment)[-1]
    data = segment.read_bytes()
    segment.write_bytes(data + data[start : start + (end - start) // 2])  # a crash halfway through a write
    size = segment.stat().st_size
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path / "data")))
    assert again.library.version == versions[-1] and set(again.seen) == {f"t:{i}:2" for i in range(5)}
    assert again.storage.status["unfinished_tails"] == 1 and again.storage.status["lost_records"] == 0
    assert not (tmp_path / "data" / "quarantine").exists() and segment.stat().st_size == size  # nothing cut
    # The next run writes to a new segment, so the torn tail never sits before a record.
    ack, _ = ingest(again, episode(9))
    assert ack["ids"] == ["t:9:2"]
    again.close(save=False)
    third = offline(tmp_path / "data", tmp_path)
    assert "t:9:2" in third.seen and third.storage.status["lost_records"] == 0


def test_a_damaged_record_in_the_middle_is_reported_and_every_other_one_recovered(tmp_path):
    segment, versions, epoch = journal_of(tmp_path, 10)
    spans = record_spans(segment)
    episodes = [s for s in spans if s[2]["t"] == "episode"]
    start, end, rec = episodes[4]
    assert rec["id"] == "t:4:2"
    flip(segment, start + (end - start) * 3 // 4)  # inside the body: the CRC catches it
    size = segment.stat().st_size
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path / "data"), snapshot_every=10**9))
    assert again.storage.status["lost_records"] == 1 and again.storage.status["lost_episode_ids"] == ["t:4:2"]
    assert again.errors["journal.lost"] == 1
    assert set(again.seen) == {f"t:{i}:2" for i in range(10)} - {"t:4:2"}  # every intact record is back
    assert segment.exists() and segment.stat().st_size == size  # not truncated, not deleted
    (copy,) = (tmp_path / "data" / "quarantine").iterdir()
    assert copy.read_bytes() == segment.read_bytes()
    # The new epoch starts before the loss: a replica that saw the lost record reloads, one before it catches up.
    assert since(again, versions[-1], epoch)["snapshot_needed"]
    assert since(again, versions[3], epoch).get("snapshot_needed") is None
    again.close(save=False)
    # Recovery wrote a snapshot of what it rebuilt, so the damage is not found again.
    third = offline(tmp_path / "data", tmp_path)
    assert third.storage.status["lost_records"] == 0 and set(third.seen) == set(again.seen)
    assert third.library.version == again.library.version


def test_damage_at_the_end_of_a_complete_record_is_not_taken_for_a_torn_tail(tmp_path):
    segment, versions, _ = journal_of(tmp_path, 4)
    start, end, rec = record_spans(segment)[-1]
    flip(segment, end - 2)  # the whole last record is there, and its CRC fails: it was acknowledged
    again = Engine(WORLD, EngineConfig(data_dir=str(tmp_path / "data")))
    assert again.storage.status["lost_records"] >= 1 and again.storage.status["lost_episode_ids"] == [rec["id"]]
    assert again.library.version == versions[-2]
    assert any((tmp_path / "data" / "quarantine").iterdir())
    again.close()


def test_a_damaged_snapshot_falls_back_to_the_previous_one_and_the_journal(tmp_path):
    data = tmp_path / "data"
    engine = Engine(WORLD, EngineConfig(data_dir=str(data), snapshot_every=4))
    for i in range(9):
        ingest(engine, episode(i))
    before = engine.library.snapshot()
    engine.close()  # a snapshot at exit
    snaps = sorted(data.glob("snapshot-*.snap"))
    assert len(snaps) == 2  # the newest two are kept
    flip(snaps[-1], snaps[-1].stat().st_size // 2)
    again = Engine(WORLD, EngineConfig(data_dir=str(data), snapshot_every=4))
    after = again.library.snapshot()
    assert after["version"] == before["version"] and len(after["sequences"]) == len(before["sequences"])
    assert [s["weight"] for s in after["sequences"]] == [s["weight"] for s in before["sequences"]]
    assert again.storage.status["lost_records"] == 0 and again.storage.status["quarantined"]
    assert not snaps[-1].exists() and set(again.seen) == {f"t:{i}:2" for i in range(9)}
    again.close()


def test_a_full_disk_refuses_episodes_keeps_serving_reads_and_recovers(tmp_path):
    data = tmp_path / "data"
    with small_disk(data):
        engine = Engine(WORLD, EngineConfig(data_dir=str(data), snapshot_every=10**9, storage_retry_s=0.0))
        ack, _ = ingest(engine, episode(0))
        assert ack["ids"] == ["t:0:2"]
        version = engine.library.version
        fill(data)
        batch = [episode(i, moves=10) for i in range(1, 41)]  # more than the last page of the segment holds
        replies, pub = engine.ingest_batch([S.pack({"t": "batch", "episodes": batch})])
        err = S.unpack(replies[0], S.Limit.ERROR)
        assert err["t"] == "error" and err["code"] == "storage" and pub is None
        assert not engine.storage.status["ok"] and engine.library.version == version  # memory is the disk's state
        assert set(engine.seen) == {"t:0:2"}
        assert since(engine, 0)["to"] == version  # reads go on
        assert not list(data.glob("*.tmp"))
        engine.tick()  # still full
        assert not engine.storage.status["ok"] and engine.storage.status["retries"] == 1
        os.unlink(data / "filler")
        engine.tick()
        assert engine.storage.status["ok"]
        ack, _ = ingest(engine, *batch)  # the retry is applied, not taken for a duplicate
        assert ack["ids"] == [e["id"] for e in batch] and not ack["duplicates"]
        engine.close(save=False)
        back = offline(data, tmp_path)
        assert set(back.seen) == {"t:0:2"} | set(ack["ids"]) and back.storage.status["lost_records"] == 0


def test_a_snapshot_that_does_not_fit_leaves_no_temp_file_and_ingest_goes_on(tmp_path):
    data = tmp_path / "data"
    with small_disk(data, "256k"):
        engine = Engine(WORLD, EngineConfig(data_dir=str(data), snapshot_every=3, storage_retry_s=3600))
        ingest(engine, episode(0))
        fill(data)
        os.truncate(data / "filler", os.path.getsize(data / "filler") - 3000)  # room for records, not a snapshot
        acked = []
        for i in range(1, 4):
            ack, _ = ingest(engine, episode(i))
            acked += ack.get("ids", [])
        assert engine.storage.status["snapshot_failures"] == 1 and engine.storage.status["ok"]  # retried in an hour, not per batch
        assert acked == ["t:1:2", "t:2:2", "t:3:2"] and not list(data.glob("*.tmp"))
        engine.close(save=False)
        assert set(offline(data, tmp_path).seen) == {f"t:{i}:2" for i in range(4)}


def held_snapshots(engine):
    """Hold the background snapshot writer until the returned event is set."""
    gate, write = threading.Event(), engine.storage.journal.snapshot_write
    engine.storage.journal.snapshot_write = lambda job: (gate.wait(30), write(job))
    return gate


def test_a_snapshot_written_in_the_background_lets_ingest_go_on_and_loses_nothing(tmp_path):
    """The service's mode: its tick starts a snapshot, a thread of its own writes the file
    while episodes are committed, and the next tick accounts it; what was committed meanwhile
    stays in the journal and is counted towards the next snapshot."""
    data = tmp_path / "data"
    cfg = EngineConfig(data_dir=str(data), snapshot_every=3, snapshot_journal_ratio=0.0)
    engine = Engine(WORLD, cfg, background_snapshots=True)
    gate = held_snapshots(engine)
    for i in range(3):
        ingest(engine, episode(i))
    assert not list(data.glob("snapshot-*")), "ingest itself never snapshots in this mode"
    engine.tick()  # due: packed here, written by the writer thread
    acked = []
    for i in range(3, 8):  # committed while the snapshot is being written
        acked += ingest(engine, episode(i))[0]["ids"]
    engine.tick()
    assert acked == [f"t:{i}:2" for i in range(3, 8)] and engine.storage.snapshot_due() is False
    assert not list(data.glob("snapshot-*.snap"))
    gate.set()
    engine.storage.snapshot_poll(wait=True)
    j = engine.storage.journal
    (snap,) = data.glob("snapshot-*.snap")
    assert snapshot_verifies(snap) and j.snapshot_lsn < j.committed_lsn
    assert j.records_since_snapshot == 5 and j.bytes_since_snapshot > 0
    engine.tick()  # due again: the five records written meanwhile
    engine.close(save=False)  # waits for the one in flight
    assert len(list(data.glob("snapshot-*.snap"))) == 2 and not list(data.glob("*.tmp"))
    back = offline(data, tmp_path)
    assert set(back.seen) == {f"t:{i}:2" for i in range(8)} and back.storage.status["lost_records"] == 0


def test_a_background_snapshot_that_does_not_fit_is_counted_and_ingest_goes_on(tmp_path):
    data = tmp_path / "data"
    with small_disk(data, "256k"):
        cfg = EngineConfig(data_dir=str(data), snapshot_every=3, storage_retry_s=3600)
        engine = Engine(WORLD, cfg, background_snapshots=True)
        ingest(engine, episode(0))
        fill(data)
        os.truncate(data / "filler", os.path.getsize(data / "filler") - 3000)  # room for records, not a snapshot
        for i in range(1, 4):
            ingest(engine, episode(i))
        engine.tick()
        engine.storage.snapshot_poll(wait=True)
        assert engine.storage.status["snapshot_failures"] == 1 and engine.storage.status["ok"]
        assert not engine.storage.snapshot_due()  # retried in an hour, not per tick
        assert ingest(engine, episode(4))[0]["ids"] == ["t:4:2"] and not list(data.glob("*.tmp"))
        engine.close(save=False)
        assert set(offline(data, tmp_path).seen) == {f"t:{i}:2" for i in range(5)}


def test_since_and_snapshot_pages_rebuild_the_library():
    from slearn.shared.library import SequenceLibrary

    engine = Engine(WORLD, EngineConfig(data_dir=None, snapshot_page=2))
    for i in range(5):
        ingest(engine, episode(i))
    first = S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": 0})), S.Limit.SNAPSHOT)
    assert first["pages"] == 3 and first["epoch"] == engine.epochs.current
    version = first["version"]
    seqs = list(first["sequences"])
    ingest(engine, episode(9))  # the library moves on while a replica pages
    for page in (1, 2):
        seqs += S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": page, "version": version})),
                         S.Limit.SNAPSHOT)["sequences"]
    replica = SequenceLibrary.from_snapshot(S.decode_snapshot({**first, "sequences": seqs}, LAYOUT, 3, WORLD["n_magnitudes"]),
                                            LAYOUT.size)
    assert replica.version == version
    reply = since(engine, version, first["epoch"])
    assert reply["from"] == version and not reply["more"]
    for enc in reply["changes"]:
        replica.apply(S.decode_change(enc, LAYOUT, 3, WORLD["n_magnitudes"]))
    assert replica.version == engine.library.version and len(replica) == len(engine.library)
    for r in range(engine.library.index.n_rows):
        q = engine.library.state(r)
        assert len(replica.index.query(q)) == len(engine.library.index.query(q))
    # A version from the future, or an epoch the engine never had, needs a snapshot; an old page is stale.
    assert since(engine, 10**6)["snapshot_needed"]
    assert since(engine, version, "another")["snapshot_needed"]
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
    block = S.pack({"t": "match", "states": S.encode_state(LAYOUT, start, "packed")["d"]})  # one packed row
    assert S.unpack(engine.match(block), S.Limit.PLAN)["plan"] == plan
    ragged = S.unpack(engine.match(S.pack({"t": "match", "states": b"\x00" * 3})), S.Limit.ERROR)
    assert ragged["code"] == "schema" and "a multiple of" in ragged["error"]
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


def test_only_the_engine_services_worker_thread_reads_the_library(monkeypatch):
    """The library has one writer, the service's worker thread; whatever reads it (the periodic
    log here) runs there too. The main thread's log once iterated the sequences while the
    worker changed them ("dictionary changed size during iteration") and ended the Engine."""
    import threading
    import time

    import zenoh

    from slearn.services.engine import service as svc

    monkeypatch.setattr(svc, "LOG_EVERY_S", 0.0)  # log at every turn of the worker's loop
    engine = Engine(WORLD, EngineConfig(data_dir=None))
    readers, stats = [], engine.library.stats

    def watched():
        readers.append(threading.current_thread().name)
        return stats()

    engine.library.stats = watched
    conf = zenoh.Config()
    for key, value in (("mode", '"peer"'), ("scouting/multicast/enabled", "false"), ("listen/endpoints", "[]")):
        conf.insert_json5(key, value)
    stop = threading.Event()
    runner = threading.Thread(target=svc.run, args=(engine, conf, "t", stop), name="service-main")
    runner.start()
    try:
        deadline = time.monotonic() + 30
        while len(readers) < 3 and time.monotonic() < deadline:
            stop.wait(0.05)
    finally:
        stop.set()
        runner.join(30)
    assert len(readers) >= 3 and set(readers) == {"engine-worker"}


def test_a_frozen_copy_is_the_same_bytes_live_and_recovered(tmp_path):
    """A live Engine's snapshot re-uses what it encoded before (trails that came packed, the
    sequences of its last copy) and sets the weights of the moment; the Engine recovered from
    its folder encodes every sequence afresh. Both give the same bytes."""
    from slearn.services.bench.ingest import describe_world
    from slearn.services.bench.pipeline import synthetic_episodes

    world = describe_world("arm", motion="kinematic")
    eps = synthetic_episodes(240, 0)
    engine = Engine(world, EngineConfig(data_dir=str(tmp_path), snapshot_every=10**9))
    engine.ingest_batch([S.pack({"t": "batch", "episodes": eps[:120]})])
    first = [b"".join(a) for a in engine._frozen_copy()]
    assert len(first) > 20
    for k, ep in enumerate(eps[120:140]):  # outcomes of stored plans: weights change, some fall
        ep["plans"] = [[k, 0, 0, 1, 1, k % 3 == 0]]
    engine.ingest_batch([S.pack({"t": "batch", "episodes": eps[120:]})])
    live = [b"".join(a) for a in engine._frozen_copy()]
    assert engine.library.counters.reinforced and engine.library.counters.weakened and live != first
    engine.close(save=False)
    again = Engine(world, EngineConfig(data_dir=str(tmp_path), snapshot_every=10**9))
    assert [b"".join(a) for a in again._frozen_copy()] == live


def test_a_snapshot_and_its_pages_hold_each_sequence_as_its_add_with_the_weights_of_the_moment(tmp_path):
    """The snapshot file and the pages a replica downloads splice each sequence's packed add
    in by reference; unpacked, they are the library's adds with its weights, as packing each
    add afresh gives them."""
    import msgpack

    from slearn.services.bench.ingest import describe_world
    from slearn.services.bench.pipeline import synthetic_episodes
    from slearn.services.engine.frames import read_snapshot_file

    world = describe_world("arm", motion="kinematic")
    eps = synthetic_episodes(300, 1)
    for k, ep in enumerate(eps[150:190]):  # outcomes of stored plans: weights change, some fall
        ep["plans"] = [[k, 0, 0, 1, 1, k % 3 == 0]]
    engine = Engine(world, EngineConfig(data_dir=str(tmp_path), snapshot_every=10**9, snapshot_page=7))
    engine.ingest_batch([S.pack({"t": "batch", "episodes": eps[:150]})])
    engine.write_snapshot()  # the first copy: the next one re-uses what this one packed
    engine.ingest_batch([S.pack({"t": "batch", "episodes": eps[150:]})])
    lib = engine.library
    assert lib.counters.reinforced and lib.counters.weakened
    rows = lib.index.packed_rows()
    expected = [
        msgpack.unpackb(msgpack.packb({**S.encode_change(lib.add_of(seq, rows), engine.layout), "weight": float(seq.weight),
                                       "successes": seq.successes, "failures": seq.failures}, use_bin_type=True))
        for seq in (lib.sequences[i] for i in sorted(lib.sequences))
    ]
    assert len(expected) > 40
    doc = read_snapshot_file(engine.write_snapshot())
    assert doc["sequences"] == expected and doc["version"] == lib.version
    first = S.unpack(engine.snapshot(S.pack({"t": "snapshot"})), S.Limit.SNAPSHOT, "snapshot")
    pages = [first] + [
        S.unpack(engine.snapshot(S.pack({"t": "snapshot", "page": k, "version": first["version"]})), S.Limit.SNAPSHOT)
        for k in range(1, first["pages"])
    ]
    assert [s for page in pages for s in page["sequences"]] == expected
    engine.close(save=False)
