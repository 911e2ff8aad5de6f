"""Storage faults of a real Engine process over a real router on loopback: nothing acknowledged is lost.

Episodes go in through the Planner's own EpisodeSender (in this process) or a real Planner
and World; the faults are real: a tmpfs filled to the last byte (see storage_helpers), a
SIGSTOPped engine, bytes flipped in the files, a folder restored from an older copy, a
second engine with the same id. Every test reads the folder afterwards with the Engine's own
recovery and checks each acknowledged episode is in it.
"""

from __future__ import annotations

import os
import shutil
import signal

import pytest

from services_harness import local_cluster
from slearn.services.planner.sender import EpisodeSender
from slearn.shared import keys
from storage_helpers import LAYOUT, episode, fill, flip, offline, record_spans, small_disk


@pytest.fixture
def services(tmp_path):
    s = local_cluster(tmp_path)
    yield s
    s.close()


def start_engine(services, *extra: str, retry_s: float = 0.5) -> dict:
    settings = services.root / "engine.toml"
    settings.write_text(f"[engine]\nstorage_retry_s = {retry_s}\n")
    services.engine("engine", "--settings", str(settings), *extra, wait=False)
    return services.wait(lambda: services.client().engine_stats(), 60, "the engine")


def sender_for(services, timeout: float = 2.0) -> EpisodeSender:
    services.client()
    sender = EpisodeSender(services.session, keys.key(services.ns, keys.ENGINE_INGEST, "main"), timeout=timeout)
    sender.start()
    return sender


def send(sender, ids: list[str], episodes) -> None:
    for ep in episodes:
        ids.append(ep["id"])
        sender.submit(ep["id"], ep)


def settled(sender, n: int) -> bool:
    return sender.pending() == 0 and sender.counts["acked"] + sender.counts["duplicates"] >= n


def deliver(services, sender, ids: list[str], episodes) -> None:
    """Send ``episodes`` and wait until the engine settled every episode sent so far."""
    send(sender, ids, episodes)
    services.wait(lambda: settled(sender, len(ids)), 60, "episodes acknowledged")


def test_a_full_disk_refuses_episodes_keeps_reads_and_loses_nothing(services, tmp_path):
    data = tmp_path / "engine"
    with small_disk(data, "1m"):
        start_engine(services, "--snapshot-every", "1000000")
        client = services.client()
        sender, ids = sender_for(services), []
        try:
            deliver(services, sender, ids, [episode(i) for i in range(20)])
            fill(data)
            send(sender, ids, [episode(i, moves=10) for i in range(20, 120)])
            st = services.wait(lambda: (s := client.engine_stats())["storage"]["error"] and s, 60, "a storage error")
            assert not st["storage"]["ok"] and "No space left" in st["storage"]["error"]
            services.wait(lambda: sender.counts.get("retry.storage", 0) >= 2, 60, "the sender retrying")
            assert sender.counts["rejected"] == 0 and sender.pending() > 0
            # Reads go on: stats, match, a whole snapshot.
            assert client.snapshot()["version"] == st["library"]["version"]
            assert client.match(LAYOUT, [LAYOUT.sparse([3, 41, 450])])["plan"] is not None
            assert not list(data.glob("*.tmp"))
            os.unlink(data / "filler")  # space returns: the engine finds out by itself
            services.wait(lambda: settled(sender, 120), 90, "every episode acknowledged")
            assert client.engine_stats()["storage"]["ok"] and sender.counts["rejected"] == 0
            assert "STORAGE FAILED" in services.procs["engine"].log_text()
        finally:
            sender.stop(drain_s=0)
        services.kill("engine")
        back = offline(data, tmp_path)
        assert set(ids) <= set(back.seen) and back.storage.status["lost_records"] == 0


def test_a_stalled_engine_is_retried_not_rejected(services, tmp_path):
    start_engine(services)
    sender, ids = sender_for(services, timeout=1.0), []
    try:
        deliver(services, sender, ids, [episode(i) for i in range(10)])
        pid = services.procs["engine"].pid
        os.kill(pid, signal.SIGSTOP)
        try:
            send(sender, ids, [episode(i) for i in range(10, 20)])
            services.wait(lambda: sender.counts.get("retry.zenoh", 0) + sender.counts.get("retry.no-engine", 0) >= 2,
                          60, "timeouts retried")
        finally:
            os.kill(pid, signal.SIGCONT)
        services.wait(lambda: settled(sender, 20), 60, "every episode acknowledged")
        assert sender.counts["rejected"] == 0
    finally:
        sender.stop(drain_s=0)
    services.kill("engine")
    assert set(ids) <= set(offline(tmp_path / "engine", tmp_path).seen)


def test_a_damaged_snapshot_is_quarantined_and_the_library_comes_back_whole(services, tmp_path):
    start_engine(services, "--snapshot-every", "5")
    client = services.client()
    sender, ids = sender_for(services), []
    try:
        deliver(services, sender, ids, [episode(i) for i in range(30)])
    finally:
        sender.stop(drain_s=0)
    before = client.snapshot()
    assert services.stop("engine") == 0  # a snapshot at exit
    newest = sorted((tmp_path / "engine").glob("snapshot-*.snap"))[-1]
    flip(newest, newest.stat().st_size // 2)
    start_engine(services, "--snapshot-every", "5")
    st = client.engine_stats()
    assert st["storage"]["quarantined"] and st["storage"]["lost_records"] == 0
    after = client.snapshot()
    assert after["version"] == before["version"] and after["sequences"] == before["sequences"]
    assert "fails its checksum" in services.procs["engine"].log_text()


def durable_ids(data) -> set[str]:
    """Every episode id the folder holds (snapshot dedup list and journal records), read before damage."""
    from slearn.services.engine.journal import Journal

    snap, records = Journal(data).load()
    return set(snap["episode_ids"] if snap else []) | {r["id"] for r in records}


def replica_matches_engine(services):
    """The planner's replica is synced at the engine's version with as many sequences (or None)."""
    client = services.client()
    e, p = client.engine_stats()["library"], client.planner_stats("p0")
    return p["synced"] and p["version"] == e["version"] and p["library"] == e["sequences"] and p


def test_a_damaged_journal_record_is_reported_and_replicas_that_saw_it_reload(services, tmp_path):
    data = tmp_path / "engine"
    start_engine(services, "--snapshot-every", "1000000")
    services.planner("p0", "w0")
    services.world("w0", seed=3)
    client = services.client()
    services.wait(lambda: client.planner_stats("p0")["sender"]["acked"] >= 60, 90, "acknowledged episodes")
    # The replica must have seen every change before the engine dies, the damaged one among
    # them (a change batch still on its way when the engine was killed left nothing to reload).
    services.stop("w0")
    services.wait(lambda: replica_matches_engine(services), 60, "the replica to catch up")
    services.kill("engine")
    acked = durable_ids(data)
    segment = sorted(data.glob("journal-*.wal"))[-1]
    changed = [s for s in record_spans(segment) if s[2]["t"] == "episode" and s[2]["changes"]]
    start, end, lost = changed[len(changed) // 2]
    flip(segment, start + (end - start) * 3 // 4)  # in its changes, past the id (which the report names)
    st = start_engine(services, "--snapshot-every", "1000000")
    assert st["storage"]["lost_records"] == 1 and st["storage"]["lost_episode_ids"] == [lost["id"]]
    assert st["errors"]["journal.lost"] == 1
    log = services.procs["engine"].log_text()
    assert "DATA LOST" in log and lost["id"] in log
    assert [p.name.split(".wal")[0] for p in (data / "quarantine").iterdir()] == [segment.stem]
    # The replica had seen the lost change: it reloads and ends equal to the engine.
    p = services.wait(lambda: replica_matches_engine(services), 60, "the replica to reload")
    assert p["replica"]["resyncs"] >= 1
    services.kill("engine")
    back = offline(data, tmp_path)
    assert acked - {lost["id"]} <= set(back.seen) and lost["id"] not in back.seen


def test_an_engine_restored_from_an_older_copy_makes_replicas_reload(services, tmp_path):
    data, copy = tmp_path / "engine", tmp_path / "older"
    start_engine(services)
    services.planner("p0", "w0")
    services.world("w0", seed=1)
    client = services.client()
    services.wait(lambda: client.engine_stats()["library"]["sequences"] >= 20, 90, "a library")
    assert services.stop("engine") == 0
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns("lock"))
    old = start_engine(services)["library"]
    services.wait(lambda: client.engine_stats()["library"]["version"] >= old["version"] + 100, 90, "the library to grow")
    services.stop("w0")
    ahead = services.wait(lambda: replica_matches_engine(services), 60, "the replica to follow")
    services.kill("engine")
    shutil.rmtree(data)
    shutil.copytree(copy, data)
    restored = start_engine(services)["library"]
    assert restored["version"] < ahead["version"]
    p = services.wait(lambda: replica_matches_engine(services), 60, "the replica to reload the restored library")
    assert p["replica"]["resyncs"] >= 1


def test_a_second_engine_with_the_same_id_refuses_to_start(services, tmp_path):
    start_engine(services)
    twin = services.add("twin", "engine", ["engine", "--world", "planar", "--data", str(tmp_path / "twin"),
                                           *services.service_flags()], wait=False)
    twin.stopping = True  # its exit is what the test waits for, not a crash
    assert twin.proc.wait(60) != 0
    assert "another engine with this id is already alive" in twin.log_text()
    assert services.client().alive("engine") == ["main"]
    assert services.client().engine_stats()["engine"] == "main"
