"""Learning through two Zenoh routers linked as sites (docs/deploy.md, "Sites").

Router A holds the Engine's site, router B (a zenoh session in router mode, connected to A)
the workers' site: the Planner and the planar World connect to B, so every episode,
library change and query crosses the link between the routers. Real processes on
loopback, multicast scouting off, explicit endpoints.
"""

from __future__ import annotations

import pytest

import json

from slearn.services.bench.trace import PARTS, hop_parts
from slearn.services.runner_parallel import TwoSites, UpCluster

MOVES = 3000


@pytest.mark.parametrize("hot_path", ["peer", "client"])
def test_a_planner_and_world_behind_router_b_learn_with_the_engine_behind_router_a(tmp_path, hot_path):
    with TwoSites(tmp_path, "planar", workers=1, namespace="sites", seed=2, hot_path=hot_path) as sites:
        sites.start_all()
        assert sites.endpoint_b != sites.endpoint
        assert f"--connect {sites.endpoint} " in " ".join(sites.procs["engine"].args) + " "
        for name in ("p0", "w0"):
            assert f"--connect {sites.endpoint_b} " in " ".join(sites.procs[name].args) + " "
        client = sites.client(timeout=5.0)  # this process is a client of router A
        first = client.planner_stats("p0")
        sites.wait(lambda: client.planner_stats("p0")["moves"] >= MOVES, 300, f"{MOVES} moves", every=0.5)
        sites.stop("w0")
        # Every episode the Planner finished reaches the Engine behind the other router.
        sites.wait(lambda: client.planner_stats("p0")["pending_episodes"] == 0, 60, "the send queue to drain")
        stats = client.planner_stats("p0")
        engine = client.engine_stats()
        world = stats["worlds"]["w0"]
        sender = stats["sender"]  # an acknowledgement lost on the way makes a retry a duplicate
        assert engine["library"]["episodes"] == world["episodes"] == sender["acked"] + sender["duplicates"]
        assert sender["rejected"] == 0 and stats["errors_total"] == 0 and engine["errors_total"] == 0
        # It learned: the curriculum moved on and the library grew, and the replica at site B
        # holds what the Engine at site A holds.
        assert world["p"] > first["worlds"].get("w0", {}).get("p", 0.0) and world["p"] > 5.0, world
        assert engine["library"]["sequences"] > 10
        sites.wait(lambda: client.planner_stats("p0")["version"] == client.engine_stats()["library"]["version"], 30,
                   "the replica to catch up")
        assert client.planner_stats("p0")["library"] == engine["library"]["sequences"]


@pytest.mark.parametrize("spin_us", [0, 2000])
def test_the_parts_of_a_traced_move_tile_its_time(tmp_path, spin_us):
    """`slearn bench trace`: every part is a difference of one machine-wide clock taken in the
    order the move happens, so none is negative, and nearly every state's round trip is whole;
    with the services spinning for their messages too (no callback: the loop stamps a hot
    message when it finds it)."""
    trace = tmp_path / "trace"
    trace.mkdir()
    with UpCluster(tmp_path / "run", "planar", 1, namespace="trace", trace=trace, spin_us=spin_us) as cluster:
        cluster.start_all()
        client = cluster.client()
        cluster.wait(lambda: client.planner_stats("p0")["moves"] >= 500, 120, "500 moves")
    got = hop_parts(json.loads((trace / "w0.json").read_text()), json.loads((trace / "p0.json").read_text()))
    assert got["moves"] >= 400 and got["resets"] > 0
    assert all(got["parts"][k] >= 0 for k in PARTS), got["parts"]
    assert got["unjoined"] <= max(5, 0.05 * got["moves"]), got
    assert abs(got["move_ms"] - 1e3 / got["traced_moves_per_s"]) < 1e-6 * got["move_ms"]
    assert 0 < got["hop_ms"] < got["move_ms"]
