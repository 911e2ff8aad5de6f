"""The distributed system: real processes over a real Zenoh router on loopback.

End to end on the arm world, pooling across planners, faults (a world, the engine and the
planner killed), clean shutdown. Every service is its own process (services.common.cluster).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from slearn.services.common.cluster import free_port
from slearn.shared.metrics import read_jsonl
from services_harness import local_cluster


@pytest.fixture
def services(tmp_path):
    s = local_cluster(tmp_path)
    yield s
    s.close()


def engine_stats(services):
    return services.client().engine_stats()


def planner_stats(services, pid):
    return services.client().planner_stats(pid)


def test_slearn_up_two_arm_worlds_pool_into_one_library(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "slearn.services.cli", "up", "--world", "arm", "--workers", "2", "--moves", "4000",
         "--port", str(free_port()), "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["moves"] >= 4000 and set(summary["exit_codes"].values()) == {0}
    assert summary["engine_errors"] == {}, "every episode the planner sent was valid"
    rows = read_jsonl(out / "metrics.jsonl")
    assert rows[0]["p"] < rows[-1]["p"] or max(r["p"] for r in rows) > 0  # p moved from 0
    assert (out / "progress.png").stat().st_size > 1000
    # The library the engine saved holds episodes of both workers.
    from slearn.services.engine.journal import Journal

    snap, records = Journal(out / "engine").load()
    assert snap is not None and snap["sequences"], "the engine saved a non-empty library"
    workers = {s["worker"] for s in snap["sequences"]}
    assert workers == {"w0", "w1"}
    for name in ("router", "engine", "p0", "w0", "w1"):
        assert (out / "logs" / f"{name}.log").exists()


def test_a_later_planner_gets_the_library_and_uses_it(services):
    services.engine()
    services.planner("p0", "w0")
    services.world("w0", seed=1)
    services.wait(lambda: engine_stats(services)["library"]["success_sequences"] >= 40, 60, "a library")
    services.stop("p0")
    services.stop("w0")
    version = engine_stats(services)["library"]["version"]
    services.planner("p1", "w1")
    services.world("w1", seed=2)
    st = services.wait(lambda: (s := planner_stats(services, "p1"))["worlds"].get("w1", {}).get("episodes", 0) >= 10
                       and s, 60, "p1's first episodes")
    assert st["version"] >= version  # it started from the engine's library, not from scratch
    w1 = st["worlds"]["w1"]
    assert w1["first_plan_episode"] is not None and w1["first_plan_episode"] <= 3
    # The library now holds episodes of both workers, through two planners.
    services.wait(lambda: {s["worker"] for s in services.client().snapshot()["sequences"]} >= {"w0", "w1"}, 60,
                  "sequences of both workers")


def test_killed_world_is_seen_gone_while_the_other_goes_on(services):
    services.engine()
    services.planner("p0", "all")
    services.world("w0", seed=1)
    services.world("w1", seed=2)
    client = services.client()
    services.wait(lambda: client.alive("world") == ["w0", "w1"], 30, "two worlds")
    services.wait(lambda: planner_stats(services, "p0")["worlds"].get("w1", {}).get("moves", 0) > 50, 30, "moves")
    services.kill("w0")
    services.wait(lambda: client.alive("world") == ["w1"], 30, "w0 gone from liveliness")
    st = services.wait(lambda: (s := planner_stats(services, "p0"))["worlds"]["w0"]["alive"] is False and s, 30,
                       "the planner to see w0 gone")
    before = st["worlds"]["w1"]["moves"]
    services.wait(lambda: planner_stats(services, "p0")["worlds"]["w1"]["moves"] > before + 200, 30, "w1 going on")
    from slearn.services.client.status import collect, render

    text = render(collect(client))
    assert "world w0" in text and "GONE" in text and "worlds   (1): w1" in text


def test_engine_killed_and_restarted_loses_no_acknowledged_episode(services):
    services.engine()
    services.planner("p0", "w0")
    services.world("w0", seed=3)
    services.wait(lambda: planner_stats(services, "p0")["sender"]["acked"] >= 200, 60, "acknowledged episodes")
    services.kill("engine")  # SIGKILL: no snapshot at exit, only the journal
    acked = planner_stats(services, "p0")["sender"]["acked"]
    services.engine()
    st = services.wait(lambda: engine_stats(services), 30, "the engine back")
    assert st["library"]["episodes"] >= acked
    # Planners resume: their queued episodes drain and new ones arrive.
    services.wait(lambda: planner_stats(services, "p0")["sender"]["acked"] > acked + 50, 60, "the planner resuming")
    ps = planner_stats(services, "p0")
    assert ps["sender"]["rejected"] == 0
    # The replica followed the restarted engine (same library, later version).
    services.wait(lambda: planner_stats(services, "p0")["version"] >= engine_stats(services)["library"]["version"] - 500,
                  30, "the replica to follow")


def test_killed_planner_worlds_wait_and_resume_when_it_returns(services):
    services.engine()
    services.planner("p0", "w0")
    services.world("w0", seed=4)
    client = services.client()
    services.wait(lambda: client.world_info("w0")["counts"]["moves"] > 100, 30, "moves")
    services.kill("p0")
    services.wait(lambda: client.alive("planner") == [], 30, "p0 gone")
    # Nobody drives the world now: it waits, its move count stays put.
    import time

    moves = client.world_info("w0")["counts"]["moves"]
    time.sleep(1.0)
    assert client.world_info("w0")["counts"]["moves"] == moves
    services.planner("p0", "w0")
    services.wait(lambda: client.world_info("w0")["counts"]["moves"] > moves + 100, 60, "w0 resuming")


def test_clean_shutdown_leaves_nothing_behind(services):
    services.engine()
    services.planner("p0", "w0")
    services.world("w0", seed=5)
    services.wait(lambda: engine_stats(services)["library"]["episodes"] > 20, 30, "episodes")
    procs = list(services.procs.values())
    codes = services.close()
    assert codes == {name: 0 for name in codes}, codes
    assert all(not p.alive() for p in procs)
    logs = {p.name: p.log_text() for p in procs}
    assert "library saved at version" in logs["engine"]
    assert "stopped after" in logs["p0"] and "stopped after" in logs["w0"]


def test_a_worker_started_by_hand_joins_a_running_slearn_up(tmp_path):
    import time

    from slearn.services.common.cluster import ServiceProcess, says, wait_until

    port = free_port()
    out = tmp_path / "run"
    up = ServiceProcess("up", ["up", "--world", "planar", "--workers", "1", "--minutes", "2", "--port", str(port),
                               "--out", str(out), "--quiet"], tmp_path / "up.log", ready=says("add a worker"), grace=30)
    extra = ServiceProcess("w1", ["world", "--world", "planar", "--id", "w1", "--connect", f"tcp/127.0.0.1:{port}"],
                           tmp_path / "w1.log")
    try:
        up.start().wait_ready(60)
        extra.start()

        def joined():
            rows = read_jsonl(out / "metrics.jsonl") if (out / "metrics.jsonl").exists() else []
            return rows and rows[-1]["p_by_world"].keys() >= {"w0", "w1"} and rows[-1]

        wait_until(joined, 60, "w1 in the run's figures")
        assert "driving world w1" in (out / "logs" / "p0.log").read_text()
        time.sleep(0.5)
    finally:
        assert up.stop() == 0
        extra.stop()
    assert (out / "progress.png").exists()
