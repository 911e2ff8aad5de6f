"""The services' inbox (services/common/inbox.py): callbacks and a queue, or hot keys spun on.

A real router process on a free port, and two client sessions of this process: one
publishes, the other's inbox receives. Then `slearn up` with its Worlds and Planners spinning.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from slearn.services.common.cluster import free_port
from slearn.services.common.inbox import Inbox
from _zenoh_harness import client_conf, wait_for
from services_harness import local_cluster


@pytest.fixture
def sessions(tmp_path):
    cluster = local_cluster(tmp_path)
    a, b = zenoh.open(client_conf(cluster.endpoint)), zenoh.open(client_conf(cluster.endpoint))
    yield a, b
    a.close()
    b.close()
    cluster.close()


def delivered(send, inbox: Inbox, timeout: float = 10.0):
    """Publish with ``send`` until the inbox has a message (the subscription takes a moment to reach the router)."""
    def got():
        send()
        try:
            return inbox.get(timeout=0.05)
        except queue.Empty:
            return None

    return wait_for(got, timeout, what="a message in the inbox")


@pytest.mark.parametrize("spin_s", [0.0, 0.005])
def test_hot_and_callback_keys_arrive_in_the_inbox_as_kind_and_payload(sessions, spin_s):
    pub_session, sub_session = sessions
    inbox = Inbox(spin_s)
    subs = [inbox.subscribe(sub_session, "test/hot", "state", hot=True), inbox.subscribe(sub_session, "test/cold", "changes")]
    hot, cold = pub_session.declare_publisher("test/hot"), pub_session.declare_publisher("test/cold")
    assert delivered(lambda: hot.put(b"h"), inbox) == ("state", b"h")
    assert delivered(lambda: cold.put(b"c"), inbox) == ("changes", b"c")
    while True:  # what the warm-up sent twice
        try:
            inbox.get(timeout=0.2)
        except queue.Empty:
            break
    for i in range(50):
        hot.put(b"%d" % i)
    got = [inbox.get(timeout=5.0) for _ in range(50)]
    assert got == [("state", b"%d" % i) for i in range(50)], "in order, none lost"
    inbox.put(("info", "a query"))  # a callback's item, as a queryable's
    assert inbox.get(timeout=1.0) == ("info", "a query")
    t = time.monotonic()
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.1)
    assert time.monotonic() - t < 2.0, "an empty inbox gives up at its timeout"
    for s in subs:
        s.undeclare()


@pytest.mark.parametrize("spin_s", [0.0, 0.002])
def test_a_signal_during_a_short_wait_does_not_make_it_endless(sessions, spin_s):
    """A service stops on SIGINT, whose handler runs in the middle of the loop's wait. Python
    3.11's SimpleQueue.get(timeout) then waits forever if the handler ends past the deadline;
    the inbox's get must keep returning at its timeout."""
    inbox = Inbox(spin_s)
    sub = inbox.subscribe(sessions[1], "test/quiet", "state", hot=True)
    handled = []
    old = signal.signal(signal.SIGUSR1, lambda *_: (handled.append(1), time.sleep(0.002)))
    stuck = threading.Event()

    def kick():
        for _ in range(100):
            time.sleep(0.003)
            os.kill(os.getpid(), signal.SIGUSR1)

    def watchdog():  # a get that never returns is unblocked by an item, and the test fails
        if not done.wait(10.0):
            stuck.set()
            inbox.put(("stuck", None))

    done = threading.Event()
    threads = [threading.Thread(target=kick, daemon=True), threading.Thread(target=watchdog, daemon=True)]
    try:
        for t in threads:
            t.start()
        end = time.monotonic() + 0.6
        while time.monotonic() < end and not stuck.is_set():
            with pytest.raises(queue.Empty):
                inbox.get(timeout=0.0005)
    finally:
        done.set()
        threads[0].join()
        signal.signal(signal.SIGUSR1, old)
        sub.undeclare()
    assert not stuck.is_set(), "a get interrupted by a signal never returned"
    assert len(handled) > 20, "the signals arrived during the waits"


def test_a_spin_outside_zero_to_one_second_is_refused():
    for bad in (-0.001, 2.0):
        with pytest.raises(ValueError, match="spin_s"):
            Inbox(bad)
    for bad in ("-5", "2e6", "fast"):
        proc = subprocess.run([sys.executable, "-m", "slearn.services.cli", "world", "--spin-us", bad],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and "--spin-us" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_slearn_up_with_spinning_services_makes_every_move(tmp_path):
    """The same run, spinning, on zenoh's low-latency transport (the two together once made no
    move, when two peers dialled each other at once): every move made, every service exits
    cleanly, the Engine refused nothing."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "slearn.services.cli", "up", "--world", "planar", "--workers", "2", "--planners", "2",
         "--moves", "1500", "--spin-us", "2000", "--lowlatency", "--port", str(free_port()), "--out", str(out),
         "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["moves"] >= 1500 and set(summary["exit_codes"].values()) == {0}
    assert summary["engine_errors"] == {}
    for name in ("w0", "w1", "p0", "p1"):
        assert "spinning up to 2000 us" in (out / "logs" / f"{name}.log").read_text(), name
