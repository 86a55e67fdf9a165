"""Garbage collection in the control process (server/realtime/collector.py)."""

from __future__ import annotations

import gc

import pytest

from server.realtime.collector import GcPauses, freeze_start_up


class Node:
    def __init__(self):
        self.me = self  # a cycle: only the cyclic collector can free it


@pytest.fixture
def unfreeze():
    yield
    gc.unfreeze()  # the test process's objects go back to the collector


def test_objects_alive_at_start_up_are_left_out_of_later_collections(unfreeze):
    node = Node()
    assert any(o is node for o in gc.get_objects())
    frozen = freeze_start_up()
    assert frozen == gc.get_freeze_count() > 0
    assert not any(o is node for o in gc.get_objects())  # not walked by any generation now
    later = Node()
    assert any(o is later for o in gc.get_objects())  # what comes after is collected as usual


def test_every_collection_is_counted_and_timed_per_generation():
    ticks = iter(range(0, 10_000, 3))  # a fake clock: every collection lasts 3 "seconds"
    pauses = GcPauses(clock=lambda: next(ticks))
    was_enabled = gc.isenabled()
    gc.disable()  # no automatic collection in between: only the two asked for
    pauses.install()
    try:
        pauses.install()  # once only
        gc.collect(0)
        gc.collect(2)
    finally:
        pauses.uninstall()
        if was_enabled:
            gc.enable()
    gc.collect(2)  # not counted any more
    stats = pauses.stats()
    assert stats["collections"] == [1, 0, 1]
    assert stats["pause_ms_total"] == [3000.0, 0.0, 3000.0] and stats["pause_ms_max"] == [3000.0, 0.0, 3000.0]
    assert stats["frozen"] == gc.get_freeze_count()
