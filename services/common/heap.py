"""The garbage collector's policy of a long-running service: no automatic full passes.

CPython's cycle collector runs a full pass over every container it tracks whenever enough
new ones have survived; in an Engine or a Planner that holds a large library those passes
walk the whole library again and again (about a sixth of the Engine's ingest time in a profile of
48,000 episodes, and a pause of 80 ms at 150,000 objects in which no World gets an answer).
A service therefore keeps the young generations' automatic passes (they find the short-lived
cycles of a request) but no automatic full one: every :data:`SETTLE_EVERY_S` seconds, and
after it loaded a library, :func:`settle` runs one full pass and then freezes
everything alive, so that the next full pass walks only what came since. What is frozen is
still freed when its last reference goes; only a reference cycle among frozen objects would
outlive its use, and the library's structures hold none.
"""

from __future__ import annotations

import gc
import time
from contextlib import contextmanager

SETTLE_EVERY_S = 60.0
"""Seconds between two full passes of the cycle collector."""
NEVER = 2**30
"""A third threshold that no count of younger passes reaches: no automatic full pass."""

_settled_at: float | None = None


def keep() -> None:
    """From now on this process follows the policy; and settle now (after a library was loaded)."""
    young, middle, _ = gc.get_threshold()
    gc.set_threshold(young, middle, NEVER)
    settle()


@contextmanager
def kept():
    """:func:`keep` for one run in a process that is more than that run (an experiment, a
    test session): at its end the thresholds are as they were and the heap is unfrozen."""
    global _settled_at
    saved, settled_at = gc.get_threshold(), _settled_at
    keep()
    try:
        yield
    finally:
        gc.unfreeze()
        gc.set_threshold(*saved)
        _settled_at = settled_at


def settle() -> None:
    """One full pass, then freeze what is alive (the next full pass skips it)."""
    global _settled_at
    gc.collect()
    gc.freeze()
    _settled_at = time.monotonic()


def tick(now: float | None = None) -> None:
    """Settle when the last full pass is :data:`SETTLE_EVERY_S` old (nothing before :func:`keep`)."""
    if _settled_at is not None and (time.monotonic() if now is None else now) - _settled_at >= SETTLE_EVERY_S:
        settle()
