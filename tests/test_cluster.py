"""The local cluster helper: dependency order, readiness, reverse-order stop, SIGKILL, restart, supervision.

Real services (planar world) on a free port; services.common.cluster is what `slearn up`,
the benchmarks and every other service test start them with.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from slearn.services.common.cluster import Cluster, RestartPolicy, ServiceDied, Supervisor, wait_until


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


def test_the_restart_backoff_doubles_up_to_its_cap():
    assert [RestartPolicy().delay(n) for n in range(7)] == [1, 2, 4, 8, 16, 30, 30]
    assert RestartPolicy(backoff_s=0.5, backoff_max_s=3).delay(3) == 3


def supervise(supervisor, done, what, timeout=60.0):
    def polled():
        supervisor.poll()
        return done()

    return wait_until(polled, timeout, what, every=0.05)


def test_the_supervisor_restarts_a_crashed_service_and_leaves_a_stopped_one(cluster):
    cluster.router()
    world = cluster.world("w0", seed=3)
    supervisor = Supervisor(cluster, RestartPolicy(backoff_s=0.1))
    first = world.pid
    os.kill(first, signal.SIGKILL)
    supervise(supervisor, lambda: supervisor.restarts["w0"] == 1, "the restart of w0")
    assert world.pid != first
    (event,) = supervisor.events
    assert event["service"] == "w0" and event["how"] == "signal SIGKILL" and event["attempt"] == 1
    # Back as it was: it answers under its id, and the router was not restarted.
    cluster.wait(lambda: cluster.client().world_info("w0")["id"] == "w0", 60, "w0 to answer again")
    assert world.log_text().count("world w0 (planar) up") == 2  # the same log, the same command line
    assert supervisor.restarts == {"router": 0, "w0": 1}
    # A stop that was asked for is no crash.
    cluster.stop("w0")
    for _ in range(10):  # ten polls, well past the 0.1 s backoff
        supervisor.poll()
        time.sleep(0.05)
    assert not world.alive() and supervisor.restarts["w0"] == 1 and len(supervisor.events) == 1


def test_the_supervisor_gives_up_on_a_service_that_fails_at_once_every_time(cluster):
    cluster.world("w0", "--no-such-flag", wait=False)
    supervisor = Supervisor(cluster, RestartPolicy(backoff_s=0.05, max_restarts=2))
    supervise(supervisor, lambda: supervisor.failed, "the supervisor to give up")
    assert supervisor.restarts == {"w0": 2}
    assert [e["attempt"] for e in supervisor.events] == [1, 2, 3] and supervisor.events[-1]["gave_up"]
    assert "w0 keeps failing" in supervisor.failed and "exit code 2" in supervisor.failed
    assert "unrecognized arguments: --no-such-flag" in supervisor.failed  # the last lines of its log
    supervisor.poll()
    assert supervisor.restarts == {"w0": 2}, "nothing is restarted once it gave up"
