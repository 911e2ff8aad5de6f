"""A service's inbox: what Zenoh delivers, handed to the service's one move-loop thread.

Every service (World, Planner) does its work on one thread and reads what arrives from an
inbox, as ``(kind, item)`` pairs. By default every key is read through a Zenoh callback
that puts its payload on a queue; the loop blocks on the queue, so an idle service costs
nothing, and each message wakes the loop's thread from its sleep.

With ``spin_s > 0`` the subscriptions skip the callback: Zenoh keeps their samples in its
own channels (``FifoChannel``) and the loop's thread takes them from there itself, spinning
(``sched_yield`` between two looks) for up to ``spin_s`` after the last hot message (a
World's command or reset, a Planner's state) before it sleeps again in short naps. A move
then needs no Python callback, no thread hand-off and no wake-up on either side, at the
price of the core the waiting side spins on. So it pays where each World and its Planner
have a core of their own, and costs where processes outnumber the cores (a pool of 8
Worlds on 2 cores spins away the CPU its Worlds need): off by default, ``--spin-us`` turns
it on.

The queue is a ``queue.Queue``, not the faster ``queue.SimpleQueue``: on Python 3.11 a
``SimpleQueue.get(timeout=...)`` that a signal interrupts after its deadline waits forever
(the wait left is recomputed as negative, which means no timeout), so a service told to
stop by SIGINT could hang in it; ``Queue.get`` waits on a lock whose timed acquire is
recomputed correctly. A test holds that.
"""

from __future__ import annotations

import os
import queue
import time

import zenoh

CHANNEL_CAPACITY = 4096
"""Samples Zenoh holds in a key's channel: a World has at most one command in flight, a
Planner one state per World it drives, so it fills only when the loop is stalled; then
Zenoh waits (its rx thread blocks) rather than drop a sample."""
NAP_S = 0.0005
"""When the spin is over, how long the loop sleeps between two looks at the channels (the
longest a message waits after a pause of more than ``spin_s``)."""


class Inbox:
    """The hand-off from Zenoh to the service's loop; ``get`` blocks as ``queue.Queue.get``."""

    def __init__(self, spin_s: float = 0.0):
        if not 0.0 <= spin_s <= 1.0:
            raise ValueError("spin_s must be between 0 and 1 second")
        self.spin_s = spin_s
        self._queue = queue.Queue()
        self._channels: list[tuple[str, bool, object]] = []  # (kind, hot, subscriber)
        self._turn = 0
        self._last = 0.0
        self.put = self._queue.put
        """For callbacks: ``put((kind, item))``."""

    def subscribe(self, session, key: str, kind: str, hot: bool = False):
        """A subscriber whose payloads arrive as ``(kind, bytes)``; ``hot`` ones restart the spin."""
        if self.spin_s > 0:
            sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
            self._channels.append((kind, hot, sub))
            return sub
        return session.declare_subscriber(key, lambda s: self.put((kind, s.payload.to_bytes())))

    def _take(self):
        """The next sample of any channel, starting one further at each call (none waits forever)."""
        n = len(self._channels)
        self._turn = (self._turn + 1) % n
        for i in range(n):
            kind, hot, sub = self._channels[(self._turn + i) % n]
            sample = sub.try_recv()
            if sample is not None:
                if hot:
                    self._last = time.perf_counter()
                return kind, sample.payload.to_bytes()
        return None

    def get(self, timeout: float | None = None):
        """The next ``(kind, item)``; ``queue.Empty`` when ``timeout`` seconds pass without one."""
        if not self._channels:
            return self._queue.get(timeout=timeout)
        start = time.perf_counter()
        while True:
            item = self._take()
            if item is not None:
                return item
            try:
                return self._queue.get_nowait()
            except queue.Empty:
                pass
            now = time.perf_counter()
            left = None if timeout is None else timeout - (now - start)
            if left is not None and left <= 0:
                raise queue.Empty
            if now - self._last < self.spin_s:
                os.sched_yield()  # lets the other threads of this core run
                continue
            try:
                return self._queue.get(timeout=NAP_S if left is None else min(NAP_S, left))
            except queue.Empty:
                pass


def spin_us(text: str) -> float:
    """``--spin-us``: microseconds from 0 to 1,000,000."""
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of microseconds: {text!r}") from None
    if not 0.0 <= value <= 1e6:
        raise argparse.ArgumentTypeError(f"{text} is outside 0 to 1,000,000 microseconds")
    return value


def add_spin_argument(p) -> None:
    p.add_argument("--spin-us", type=spin_us, default=0.0, metavar="US",
                   help="spin up to this many microseconds after each message for the next one on the hot "
                        "path, instead of sleeping (costs a core while it spins; default: 0, off)")
