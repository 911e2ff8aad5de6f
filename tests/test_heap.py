"""The garbage collector's policy of the services (services/common/heap.py)."""

import gc
import weakref

from slearn.services.common import heap


class Node:
    def __init__(self):
        self.other = None


def test_no_automatic_full_pass_and_settle_collects_what_came_since():
    saved, passes = gc.get_threshold(), []
    count = lambda phase, info: passes.append(info["generation"]) if phase == "start" else None  # noqa: E731
    try:
        heap.keep()
        assert gc.get_threshold()[2] == heap.NEVER
        assert gc.get_freeze_count() > 0
        a, b = Node(), Node()
        a.other, b.other = b, a  # a cycle: once it is in the oldest generation, only a full pass frees it
        gc.collect(1)
        gc.collect(1)  # survived two young passes: now in the oldest generation
        ref = weakref.ref(a)
        del a, b
        gc.callbacks.append(count)
        keep = [[(i,)] for i in range(300_000)]  # enough survivors for many automatic young passes
        gc.callbacks.remove(count)
        assert passes and 2 not in passes
        assert ref() is not None
        heap.settle()
        assert ref() is None
        del keep
    finally:
        if count in gc.callbacks:
            gc.callbacks.remove(count)
        gc.unfreeze()
        gc.set_threshold(*saved)


def test_a_frozen_object_is_still_freed_with_its_last_reference():
    saved = gc.get_threshold()
    try:
        n = Node()
        ref = weakref.ref(n)
        heap.keep()
        del n
        assert ref() is None
    finally:
        gc.unfreeze()
        gc.set_threshold(*saved)


def test_tick_settles_only_when_due(monkeypatch):
    saved = gc.get_threshold()
    calls = []
    try:
        heap.keep()
        monkeypatch.setattr(heap, "settle", lambda: calls.append(1))
        at = heap._settled_at
        heap.tick(at + heap.SETTLE_EVERY_S / 2)
        assert not calls
        heap.tick(at + heap.SETTLE_EVERY_S)
        assert calls == [1]
    finally:
        gc.unfreeze()
        gc.set_threshold(*saved)


def test_kept_restores_the_collector_after_a_run():
    saved = gc.get_threshold()
    with heap.kept():
        assert gc.get_threshold()[2] == heap.NEVER
        assert gc.get_freeze_count() > 0
    assert gc.get_threshold() == saved
    assert gc.get_freeze_count() == 0
