"""The pool's curriculum: Eq. 2 over every World's moves, run by the Engine, kept with its library.

Unit tests of the fold (one update per move, in order) and of its persistence (journal and
snapshot: a restarted Engine has the p it had); then real services: several planners draw
every start from the one p, a restarted planner and a restarted Engine continue from it,
and a malformed publication is counted and changes nothing.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from slearn.services.bench import faults
from slearn.services.common.cluster import free_port
from slearn.services.engine.engine import Engine, EngineConfig
from slearn.shared import keys
from slearn.shared import schemas as S
from slearn.shared.curriculum import Curriculum, CurriculumConfig, PoolProgress, PoolShare
from slearn.shared.metrics import read_jsonl
from storage_helpers import WORLD, episode, ingest
from test_bad_input import Blocking, bad_payloads, counted, services  # noqa: F401 (services: the fixture)

FAST = CurriculumConfig(alpha=0.5)
"""Eq. 2 fast enough that a few dozen episodes move p far from 0."""


def mixed_episodes(n: int, prefix: str = "t") -> list[dict]:
    """Planar episodes of 1 to 4 moves, every third one reaching the goal."""
    return [episode(i, moves=1 + i % 4, goal=i % 3 == 0, prefix=prefix) for i in range(n)]


def replayed(episodes: list[dict], config: CurriculumConfig) -> Curriculum:
    """Eq. 2 fed the episodes' moves one by one, in order: what the Engine must hold."""
    cur = Curriculum(config)
    for ep in episodes:
        moves = len(ep["states"]) - 1
        for k in range(moves):
            cur.update(ep["goal"] and k == moves - 1)
    return cur


def test_an_episode_counts_as_its_moves_in_order():
    a, b = Curriculum(FAST), Curriculum(FAST)
    for moves, reached in [(3, False), (1, True), (10, True), (4, False)] * 30:
        a.update_episode(moves, reached)
        for k in range(moves):
            b.update(reached and k == moves - 1)
    assert (a.p, a.n_s, a.moves) == (b.p, b.n_s, b.moves) and a.p > 0


def test_a_curriculum_state_restores_exactly_and_a_malformed_one_is_refused():
    cur = Curriculum(FAST)
    for i in range(250):
        cur.update_episode(1 + i % 3, i % 4 == 0)
    back = Curriculum.restore(FAST, S.unpack(S.pack(cur.state()), S.Limit.SNAPSHOT))
    assert (back.p, back.n_s, back.moves, back.success_rate) == (cur.p, cur.n_s, cur.moves, cur.success_rate)
    for k in range(40):  # and it goes on as the original does
        assert back.update(k % 2 == 0) == cur.update(k % 2 == 0)
    for bad in ({"p": 101.0, "moves": 0, "window": b""}, {"p": 1.0, "moves": -1, "window": b""},
                {"p": 1.0, "moves": 0, "window": b"\x02"}, {"p": 1.0, "moves": 0, "window": b"\x00" * 101},
                {"p": True, "moves": 0, "window": b""}, {"moves": 0}):
        with pytest.raises(ValueError):
            Curriculum.restore(FAST, bad)
    with pytest.raises(ValueError):
        CurriculumConfig(scope="planet")


def test_a_world_share_draws_from_the_pool_and_counts_only_its_own_window():
    pool = PoolProgress()
    share = PoolShare(pool, CurriculumConfig(p_start=2.0))
    assert share.p == 2.0  # nothing heard yet
    pool.p = 40.0
    assert share.update(True) == 40.0 and share.p == 40.0 and share.n_s == 1 and share.success_rate == 1.0


def test_the_engine_folds_every_episode_in_ingest_order_and_skips_duplicates_and_rejects(tmp_path):
    engine = Engine(WORLD, EngineConfig(data_dir=None, curriculum=FAST))
    eps = mixed_episodes(60)
    ingest(engine, *eps[:30])
    ingest(engine, *eps[:10])  # retries: duplicates count no move
    bad = {**eps[30], "goal": not eps[30]["goal"]}  # a verdict: rejected, no move counted
    ack, _ = ingest(engine, bad, *eps[31:])
    assert len(ack["rejected"]) == 1
    want = replayed(eps[:30] + eps[31:], FAST)
    assert (engine.curriculum.p, engine.curriculum.n_s, engine.curriculum.moves) == (want.p, want.n_s, want.moves)
    msg = S.unpack(engine.curriculum_message(), S.Limit.CURRICULUM, "curriculum")
    assert S.decode_curriculum(msg) == (want.p, want.n_s, want.moves)
    assert S.unpack(engine.stats(S.pack({"t": "stats"})), S.Limit.STATS)["curriculum"]["moves"] == want.moves


@pytest.mark.parametrize("how", ["crash", "snapshot", "snapshot-then-journal"])
def test_a_restarted_engine_continues_from_the_p_it_had(tmp_path, how):
    data = tmp_path / "engine"
    cfg = lambda: EngineConfig(data_dir=str(data), curriculum=FAST, snapshot_every=10**9)  # noqa: E731
    engine = Engine(WORLD, cfg())
    eps = mixed_episodes(80)
    ingest(engine, *eps[:40])
    if how != "crash":
        assert engine.write_snapshot() is not None
    if how != "snapshot":
        ingest(engine, *eps[40:])
    before = engine.curriculum.state()
    engine.close(save=False)  # as a crash leaves the folder: the journal holds what was acknowledged
    again = Engine(WORLD, cfg())
    assert again.curriculum.state() == before
    assert before["moves"] == replayed(eps if how != "snapshot" else eps[:40], FAST).moves
    ingest(again, *mixed_episodes(5, prefix="after"))
    assert again.curriculum.moves > before["moves"]
    again.close()


def test_a_snapshot_with_an_unreadable_curriculum_starts_p_again_and_keeps_the_library(tmp_path):
    from slearn.services.engine.storage import restore_curriculum

    assert restore_curriculum({"curriculum": {"p": "high"}}, FAST).p == FAST.p_start
    assert restore_curriculum({}, FAST).moves == 0  # a snapshot from before the pool's curriculum


# -- real services ------------------------------------------------------------------------


def test_two_planners_of_two_worlds_learn_on_one_p(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "slearn.services.cli", "up", "--world", "planar", "--workers", "4", "--planners", "2",
         "--moves", "8000", "--port", str(free_port()), "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["planners"] == 2 and summary["engine_errors"] == {}
    rows = read_jsonl(out / "metrics.jsonl")
    assert all(r["pool"] for r in rows[1:]), "every row after the first reports the pool's curriculum"
    # Both planners drove their Worlds from the pool's p: a planner's Worlds draw from one p, and
    # the two planners' differ only by what the pool learnt between their reports (a second apart
    # at most, each move moving p by 5 alpha = 0.0125 at most).
    last = rows[-1]["p_by_world"]
    assert last["w0"] == last["w2"] and last["w1"] == last["w3"], last  # p0 drives w0, w2; p1 w1, w3
    assert abs(last["w0"] - last["w1"]) <= 0.0125 * rows[-1]["moves_per_s"] * 1.5, last
    from slearn.services.engine.journal import Journal

    snap, _ = Journal(out / "engine").load()
    assert {s["worker"] for s in snap["sequences"]} == {"w0", "w1", "w2", "w3"}
    # Every move of every World was counted once the planners drained their episodes, but those
    # of the episodes the stop cut (one per World, 2 x max_moves moves at most); and the pool's p
    # rose: the four Worlds learnt on it.
    log = (out / "logs" / "p0.log").read_text() + (out / "logs" / "p1.log").read_text()
    made = sum(int(m) for m in re.findall(r"stopped after (\d+) moves", log))
    assert made - 4 * 20 <= snap["curriculum"]["moves"] <= made
    assert snap["curriculum"]["p"] > 0 and snap["curriculum"]["moves"] >= rows[-1]["pool_moves"]
    assert "driving world w0" in log and "driving world w1" in log and "driving world w2" in log


def pool_of(client, pid: str) -> dict | None:
    return client.planner_stats(pid).get("pool")


def test_a_restarted_planner_and_engine_continue_from_the_pools_p(services, tmp_path):
    """Kill (SIGKILL) the planner, then the Engine, mid-run: after each restart the pool's p is the
    one before, less nothing acknowledged; the moves in flight (at most the episodes in progress
    and unacknowledged, 2 x max_moves moves each) are all that can be missing."""
    settings = tmp_path / "fast.toml"
    settings.write_text("[curriculum]\nalpha = 0.02\n")
    services.flags += ["--settings", str(settings)]
    client = services.client()
    services.engine()
    services.planner("p0", "w0,w1")
    services.world("w0", seed=1)
    services.world("w1", seed=2)
    services.wait(lambda: (c := pool_of(client, "p0")) and c["p"] > 5 and c, 120, "the pool's p above 5")
    # The planner dies: the Engine keeps the pool's p; the new planner's first resets use it.
    services.kill("p0")
    held = client.engine_stats()["curriculum"]
    states = []
    sub = client.session.declare_subscriber(keys.key(services.ns, keys.WORLD_STATE), lambda s: states.append(
        S.unpack(s.payload.to_bytes(), S.Limit.STATE)))
    services.planner("p0", "w0,w1")
    try:
        services.wait(lambda: sum(m["move"] == 0 for m in states) >= 2, 60, "the restarted planner's resets")
    finally:
        sub.undeclare()
    starts = [m["progress"] for m in states if m["move"] == 0]
    assert min(starts[:2]) >= held["p"] - 1.0, (starts, held)  # not p = 0, as a planner of its own would restart
    # The Engine dies: it recovers the pool's curriculum from its journal.
    before = client.engine_stats()["curriculum"]
    services.kill("engine")
    services.engine()
    after = client.engine_stats()["curriculum"]
    assert after["moves"] >= before["moves"], "every acknowledged move is still counted"
    # Episodes acknowledged between the stats query and the kill, and retried ones since the
    # restart, are at most the two Worlds' queues: their moves bound the change in p.
    moved = after["moves"] - before["moves"]
    assert abs(after["p"] - before["p"]) <= moved * 5 * 0.02 + 1e-9
    services.wait(lambda: pool_of(client, "p0")["moves"] > after["moves"], 60, "the pool going on")


def test_a_planner_counts_a_malformed_curriculum_and_keeps_the_pools_p(services):
    services.engine()
    client = services.client()
    services.planner("p0", "w9")  # a world that never comes: the planner only listens
    held = services.wait(lambda: pool_of(client, "p0"), 30, "the pool's p")
    valid = {"t": "curriculum", "engine": "main", "p": 50.0, "n_s": 3, "moves": 10}
    bad = bad_payloads(S.Limit.CURRICULUM, valid, {"p": 150.0})
    bad.append(("schema", S.pack({**valid, "moves": -1})))
    session = Blocking(client.session)
    for _, payload in bad:
        session.put(keys.key(services.ns, keys.ENGINE_CURRICULUM, "main"), payload)
    want = counted(bad, "curriculum")
    st = services.wait(lambda: (s := client.planner_stats("p0"))["errors"] == want and s, 15, "the error counts")
    assert st["pool"] == held  # the Engine's p, not a forged one
    assert services.procs["p0"].alive()
