"""The user-facing commands work as documented: benchmarks' JSON lines, `slearn query`, `--help`."""

import json
import os
import subprocess
import sys

import pytest

from slearn.services.cli import COMMANDS
from services_harness import local_cluster


def slearn(*args, timeout=300, env=None):
    proc = subprocess.run([sys.executable, "-m", "slearn.services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_every_command_has_help():
    names = [n for n, t in COMMANDS.items() if isinstance(t, str)]
    names += [f"{n} {s}" for n, t in COMMANDS.items() if isinstance(t, dict) for s in t]
    for name in names:
        assert "usage: slearn" in slearn(*name.split(), "--help"), name


def test_bench_match_json_line():
    r = last_json(slearn("bench", "match", "--sizes", "1000,3000", "--queries", "10", "--copies", "2",
                         "--brute-queries", "4", "--stall-rows", "2500", "--json"))
    assert [x["size"] for x in r["results"]] == [1000, 3000]
    assert r["config"]["add_longest_ms_inline"] > 0 and r["config"]["add_longest_ms_background"] > 0
    for x in r["results"]:
        assert {"index_p50_ms", "index_p99_ms", "brute_p50_ms", "speedup", "select_p50_ms", "select_p99_ms",
                "select_cold_p50_ms"} <= set(x)
        assert x["speedup"] > 0 and x["select_mismatches"] == 0 and x["exact"]


def test_bench_world_json_line():
    r = last_json(slearn("bench", "world", "--moves", "60", "--no-compare", "--json"))
    assert r["channels"] == 4141 and r["moves_per_s"] > 0
    assert {"physics_ms", "vision_ms", "encode_ms"} <= set(r)


def test_bench_pipeline_json_line():
    r = last_json(slearn("bench", "pipeline", "--world", "planar", "--hot-paths", "peer", "--moves", "60",
                         "--repeats", "1", "--workers", "1", "--engine-seconds", "1", "--json", timeout=600))
    assert {"inproc_moves_per_s", "zenoh_moves_per_s", "ratio", "hop_ms", "hop_parts", "workers",
            "engine_episodes_per_s", "engine_matches_per_s"} <= set(r)
    assert r["ratio"] > 0 and r["workers"]["1"] > 0 and r["engine_episodes_per_s"] > 0
    parts = r["hop_parts"]["peer"]
    assert parts["moves"] > 0 and parts["hop_ms"] > 0 and set(parts["parts"]) >= {"to_planner", "to_world"}


def test_bench_ingest_json_line():
    r = last_json(slearn("bench", "ingest", "--moves", "1500", "--repeats", "1", "--json"))
    # Every recorded episode is valid for a fresh Engine replaying them in order: its plans
    # name sequences the replayed library holds.
    assert r["episodes"] > 50 and r["acknowledged"] == r["episodes"]
    assert r["library_episodes_per_s"] > 0 and r["engine_episodes_per_s"] > 0
    assert r["library"]["episodes"] == r["episodes"] and r["library"]["sequences"] > 0


@pytest.fixture
def running(tmp_path):
    s = local_cluster(tmp_path)
    s.engine()
    s.planner("p0", "w0")
    s.world("w0", seed=1)
    s.wait(lambda: s.client().engine_stats()["library"]["success_sequences"] >= 5, 60, "a library")
    yield s
    s.close()


def test_query_stats_match_and_dump(running, tmp_path):
    flags = ["--connect", running.endpoint, "--namespace", running.ns]
    # Zenoh's own log goes to stderr: at RUST_LOG=info it logs every session it opens, and
    # stdout is still only the answer.
    stats = json.loads(slearn("query", *flags, "stats", env={**os.environ, "RUST_LOG": "info"}))
    assert stats["engine"] == "main" and stats["library"]["sequences"] > 0
    out = json.loads(slearn("query", *flags, "match", "--from-world", "w0"))
    assert set(out) == {"plan", "candidates", "version", "state"} and "vision" in out["state"]
    # A stored state matches itself: its sequence gives a plan.
    dump = tmp_path / "lib.jsonl"
    assert "sequences" in slearn("query", *flags, "dump", "--out", str(dump))
    rows = [json.loads(line) for line in dump.read_text().splitlines()]
    first = next(r for r in rows if r["kind"] == "success")
    state = ",".join(map(str, first["states"][0]))
    out = json.loads(slearn("query", *flags, "match", "--state", state))
    assert out["plan"] is not None and out["candidates"] >= 1
    status = slearn("status", *flags)
    assert "worlds   (1): w0" in status and "library:" in status
