"""shared.realtime.settle_heap / watch_gc_pauses: no startup-sized garbage collection on a
100 Hz path, and a long collection is named in the log (issue 11)."""

from __future__ import annotations

import gc
import logging
import weakref

import pytest

from shared import realtime


@pytest.fixture
def unfrozen():
    gc.unfreeze()
    yield
    gc.unfreeze()  # the test process keeps collecting everything


class _Node:  # a cycle: only the collector frees it
    def __init__(self) -> None:
        self.me = self


def test_settle_heap_freezes_what_is_alive(unfrozen) -> None:
    keep = [_Node() for _ in range(10_000)]
    realtime.settle_heap()
    assert gc.get_freeze_count() >= len(keep)
    # a full collection now walks only what was made since, not the frozen startup heap
    assert sum(gc.get_count()) < len(keep)


@pytest.mark.parametrize("collect", [True, False])
def test_settle_heap_collects_startup_garbage_first(unfrozen, collect) -> None:
    gc.disable()  # only settle_heap may collect here
    try:
        garbage = [weakref.ref(_Node()) for _ in range(1000)]  # unreachable cycles
        realtime.settle_heap(collect=collect)
        alive = sum(r() is not None for r in garbage)
    finally:
        gc.enable()
    # collected first, or (collect=False, after a reload) frozen as they are
    assert alive == (0 if collect else len(garbage))


def test_long_collection_is_logged(unfrozen, caplog, monkeypatch) -> None:
    monkeypatch.setattr(realtime._GC_WATCH, "threshold_s", 0.005)
    realtime.watch_gc_pauses(threshold_s=0.0)  # every collection is "long"
    try:
        with caplog.at_level(logging.INFO, logger="flextrack.realtime"):
            gc.collect()
        assert any("garbage collection (generation 2)" in r.message for r in caplog.records)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="flextrack.realtime"):
            realtime.settle_heap()  # its own collection is on purpose: not a pause
        assert not [r for r in caplog.records if "garbage collection" in r.message]
    finally:
        realtime.watch_gc_pauses(threshold_s=0.005)
