"""The local cluster helper: dependency order, readiness, reverse-order stop, SIGKILL, restart.

Real services (planar world) on a free port; services.common.cluster is what `slearn up`,
the benchmarks and every other service test start them with.
"""

from __future__ import annotations

import os
import signal

import pytest

from slearn.services.common.cluster import Cluster, ServiceDied


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path, namespace="test", world="planar")
    yield c
    c.close()


def test_services_start_ready_in_order_and_stop_in_reverse(cluster):
    cluster.router()
    cluster.engine()
    cluster.planner("p0", "w0")
    cluster.world("w0", seed=1)
    client = cluster.client()
    # Started means ready: each answers at once, without a wait of the test's own.
    assert client.engine_stats()["engine"] == "main"
    assert client.planner_stats("p0")["synced"]
    assert client.world_info("w0")["id"] == "w0"
    cluster.wait(lambda: client.engine_stats()["library"]["episodes"] > 3, 30, "episodes")
    procs = dict(cluster.procs)
    codes = cluster.close()
    assert list(codes) == ["w0", "p0", "engine", "router"] and set(codes.values()) == {0}, codes
    # A tier gets SIGINT only once the one after it has exited: the logs end in that order.
    ends = [procs[n].log_path.stat().st_mtime_ns for n in ("w0", "p0", "engine", "router")]
    assert ends == sorted(ends), ends
    assert "library saved at version" in procs["engine"].log_text()


def test_a_service_that_does_not_stop_is_killed_after_its_grace(cluster):
    cluster.router()
    world = cluster.world("w0")
    world.grace = 0.5
    os.kill(world.pid, signal.SIGSTOP)  # a stopped process cannot act on SIGINT
    assert world.stop() == -signal.SIGKILL


def test_a_crash_is_reported_and_a_service_restarts_as_it_was(cluster):
    cluster.router()
    world = cluster.world("w0", seed=3)
    argv, log = world.argv, world.log_path
    os.kill(world.pid, signal.SIGKILL)  # nobody asked it to stop: a crash
    world.proc.wait()
    assert world.crashed()
    with pytest.raises(ServiceDied, match="w0 exited with -9"):
        cluster.check()
    world.start().wait_ready()
    assert world.argv == argv and world.log_path == log and cluster.procs["w0"] is world
    assert world.log_text().count("world w0 (planar) up") == 2  # one log across both runs
    cluster.check()
    assert cluster.client().world_info("w0")["id"] == "w0"


def test_a_service_that_dies_while_starting_raises_with_its_log(cluster):
    cluster.router()
    with pytest.raises(ServiceDied, match="engine exited with [1-9]"):
        cluster.engine(world="no-such-world")
