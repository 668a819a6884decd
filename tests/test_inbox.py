"""Per-key drop-oldest queues with rate limits and latest-per-key state (shared.inbox), on a fake
clock."""

from __future__ import annotations

import threading

import pytest

from shared.inbox import Inbox, LatestByKey, TokenBucket
from shared.transport import is_concrete, key_accepted


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_full_queue_drops_the_oldest_item_of_that_key_only() -> None:
    box = Inbox(depth=3)
    for i in range(10):
        box.offer("flood", i)
    box.offer("quiet", "q")
    taken = [box.take(timeout=0) for _ in range(4)]
    assert box.take(timeout=0) is None
    assert sorted(taken, key=str) == sorted(
        [("flood", 7), ("flood", 8), ("flood", 9), ("quiet", "q")], key=str
    )
    assert box.stats.dropped_oldest == 7


def test_keys_are_served_round_robin() -> None:
    box = Inbox(depth=100)
    for i in range(50):
        box.offer("flood", i)
    for i in range(3):
        box.offer("stream", i)
    first = [box.take(timeout=0)[0] for _ in range(6)]
    assert first.count("stream") == 3  # not behind the 50 flood items


def test_rate_limit_per_key_leaves_other_keys_alone() -> None:
    clock = Clock()
    box = Inbox(depth=1000, rate_hz=100.0, burst=5, clock=clock)
    for i in range(500):
        box.offer("flood", i)
    box.offer("other", "x")
    served = []
    while (item := box.take(timeout=0)) is not None:
        served.append(item[0])
    assert served.count("flood") == 5  # the burst, then the bucket is empty
    assert "other" in served
    clock.t = 0.03  # 3 more tokens for the flood key
    served = [box.take(timeout=0) for _ in range(20)]
    assert sum(1 for s in served if s is not None) == 3
    clock.t = 10.0  # a long pause saves up at most the burst
    served = [box.take(timeout=0) for _ in range(20)]
    assert sum(1 for s in served if s is not None) == 5


def test_new_keys_beyond_the_limit_are_refused_until_idle_ones_expire() -> None:
    clock = Clock()
    box = Inbox(depth=4, max_keys=2, idle_s=1.0, clock=clock)
    assert box.offer("a", 1) and box.offer("b", 1)
    assert not box.offer("c", 1)
    assert box.stats.refused_keys == 1
    box.take(timeout=0), box.take(timeout=0)
    clock.t = 2.0
    assert box.offer("c", 1)


def test_take_waits_for_an_item_and_close_wakes_it() -> None:
    box = Inbox()
    got = []
    t = threading.Thread(target=lambda: got.append(box.take(timeout=5)))
    t.start()
    box.offer("k", 1)
    t.join(2)
    assert got == [("k", 1)]
    t = threading.Thread(target=lambda: got.append(box.take()))
    t.start()
    box.close()
    t.join(2)
    assert got[-1] is None and not t.is_alive()


def test_token_bucket_refills_at_its_rate() -> None:
    b = TokenBucket(rate_hz=10.0, burst=1)
    assert b.wait_s(0.0) == 0.0
    b.consume()
    assert b.wait_s(0.05) == pytest.approx(0.05)
    assert b.wait_s(0.1) == 0.0
    with pytest.raises(ValueError):
        TokenBucket(rate_hz=0.0, burst=1)


@pytest.mark.parametrize(
    ("pattern", "key", "ok"),
    [
        ("flextrack/baxter/robot/command", "flextrack/baxter/robot/command", True),
        ("flextrack/baxter/robot/command", "flextrack/baxter/robot/*", False),
        ("flextrack/baxter/robot/command", "flextrack/baxter/robot/**", False),
        ("flextrack/baxter/robot/command", "flextrack/baxter/robot/comm$*", False),
        ("flextrack/baxter/robot/command", "flextrack/**", False),
        ("flextrack/baxter/robot/command", "flextrack/*/robot/command", False),
        ("f/b/i/stream/*/desired", "f/b/i/stream/s1/desired", True),
        ("f/b/i/stream/*/desired", "f/b/i/stream/*/desired", False),
        (
            "f/b/i/stream/*/desired",
            "f/b/i/stream/s$*/desired",
            False,
        ),
        (
            "f/b/i/stream/*/desired",
            "f/b/i/stream/s/x/desired",
            False,
        ),
        ("f/b/i/stream/*/desired", "f/b/i/**", False),
    ],
)
def test_only_exact_keys_are_accepted(pattern: str, key: str, ok: bool) -> None:
    assert key_accepted(pattern, key) is ok
    assert is_concrete(key) is ("*" not in key and "$" not in key)


def test_latest_by_key_keeps_the_newest_value_per_key_and_never_loses_a_key() -> None:
    box = LatestByKey(max_keys=3)
    assert box.offer("a", True) and box.offer("b", True) and box.offer("a", False)
    assert box.offer("c", True) and not box.offer("d", True)  # 3 keys pending: refused
    assert box.refused == 1
    # oldest pending key first, each with its newest value: a's departure is not lost
    assert [box.take(0.1) for _ in range(3)] == [("a", False), ("b", True), ("c", True)]
    assert box.take(0.01) is None and box.offer("d", True)
    box.close()
    assert box.take() is None and not box.offer("e", True)
