"""Bounded, fair input queues for a Node's subscriptions (pure Python, no Zenoh in here).

A flood must cost only the stream it is on. Zenoh hands each subscription's samples to a
drop-oldest ring (never blocking Zenoh's receive path, unlike a full FIFO channel, which stalls
the whole session); a drain thread sorts them by key into an `Inbox`: one bounded FIFO per
key that drops its *oldest* sample when full (a slow consumer sees the newest data, as a robot
wants), served round-robin with a token bucket per key. One key flooding at 5000 msg/s gets at
most `rate_hz` of the worker's time; the other keys of the same subscription (other stream
sessions) keep their share.

`LatestByKey` is the variant for state (liveliness): the newest value per key, nothing
superseded kept, nothing else dropped.

    inbox = Inbox(depth=256, rate_hz=1000.0)
    inbox.offer("flextrack/baxter/inference/stream/a/desired", sample)   # drain thread
    key, sample = inbox.take(timeout=0.1)                                # worker thread
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class TokenBucket:
    """`rate_hz` tokens per second, at most `burst` saved up; one token per item served."""

    rate_hz: float
    burst: float
    tokens: float = field(init=False)
    stamp: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.burst < 1:
            raise ValueError(f"need rate_hz > 0 and burst >= 1, got {self.rate_hz}, {self.burst}")
        self.tokens = self.burst
        self.stamp = -1.0  # first refill sets it

    def _refill(self, now: float) -> None:
        if self.stamp >= 0:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate_hz)
        self.stamp = now

    def wait_s(self, now: float) -> float:
        """0 if a token is available now, else the seconds until there is one."""
        self._refill(now)
        return 0.0 if self.tokens >= 1 else (1 - self.tokens) / self.rate_hz

    def consume(self) -> None:
        self.tokens -= 1


@dataclass
class _Lane:
    items: deque
    bucket: TokenBucket | None
    last_offer: float = 0.0


@dataclass
class InboxStats:
    accepted: int = 0
    dropped_oldest: int = 0  # evicted by a newer item of the same key (queue full)
    refused_keys: int = 0  # items of a new key while `max_keys` keys were queued


class Inbox:
    """Per-key drop-oldest FIFOs, served fairly (round-robin) under a per-key rate limit."""

    def __init__(
        self,
        depth: int = 256,
        rate_hz: float | None = None,
        burst: float | None = None,
        max_keys: int = 128,
        idle_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if depth < 1 or max_keys < 1:
            raise ValueError(f"depth and max_keys must be >= 1, got {depth}, {max_keys}")
        self.depth, self.rate_hz, self.max_keys, self.idle_s = depth, rate_hz, max_keys, idle_s
        self.burst = burst if burst is not None else (max(1.0, rate_hz / 10) if rate_hz else 1.0)
        self._clock = clock
        self._lanes: OrderedDict[str, _Lane] = OrderedDict()  # order = round-robin order
        self._cond = threading.Condition()
        self._closed = False
        self.stats = InboxStats()

    def offer(self, key: str, item: Any) -> bool:
        """Queue `item` under `key`; never blocks. False if refused (too many keys, closed)."""
        now = self._clock()
        with self._cond:
            if self._closed:
                return False
            lane = self._lanes.get(key)
            if lane is None:
                self._prune(now)
                if len(self._lanes) >= self.max_keys:
                    self.stats.refused_keys += 1
                    return False
                bucket = TokenBucket(self.rate_hz, self.burst) if self.rate_hz else None
                lane = self._lanes[key] = _Lane(deque(maxlen=self.depth), bucket)
            if len(lane.items) == self.depth:
                self.stats.dropped_oldest += 1
            lane.items.append(item)
            lane.last_offer = now
            self.stats.accepted += 1
            self._cond.notify()
        return True

    def _prune(self, now: float) -> None:
        """Forget keys with nothing queued and nothing offered for `idle_s` (lock held)."""
        cutoff = now - self.idle_s
        idle = [k for k, v in self._lanes.items() if not v.items and v.last_offer < cutoff]
        for key in idle:
            del self._lanes[key]

    def take(self, timeout: float | None = None) -> tuple[str, Any] | None:
        """The next (key, item), round-robin over keys with a token; None on timeout/close."""
        deadline = None if timeout is None else self._clock() + timeout
        with self._cond:
            while not self._closed:
                now = self._clock()
                wait = self._pop_ready(now)
                if isinstance(wait, tuple):
                    return wait
                if deadline is not None:
                    left = deadline - now
                    if left <= 0:
                        return None
                    wait = left if wait is None else min(wait, left)
                self._cond.wait(wait)
        return None

    def _pop_ready(self, now: float) -> tuple[str, Any] | float | None:
        """Pop from the first key (in round-robin order) that has an item and a token;
        else the seconds until a rate-limited key gets one (None: nothing queued)."""
        soonest = None
        for key in list(self._lanes):
            lane = self._lanes[key]
            if not lane.items:
                continue
            wait = lane.bucket.wait_s(now) if lane.bucket is not None else 0.0
            if wait > 0:
                soonest = wait if soonest is None else min(soonest, wait)
                continue
            if lane.bucket is not None:
                lane.bucket.consume()
            self._lanes.move_to_end(key)  # this key was served: the others go first next time
            return key, lane.items.popleft()
        return soonest

    def pending(self) -> int:
        with self._cond:
            return sum(len(v.items) for v in self._lanes.values())

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class LatestByKey:
    """The newest value per key, handed out oldest-pending-key first; `offer` never blocks.

    For state that only its latest value matters for, such as liveliness (a token is there or
    not): a burst of changes on one key costs one entry, and nothing but superseded values is
    ever dropped, so a departure is never lost behind a flood of arrivals (a drop-oldest ring
    would lose it). Beyond `max_keys` pending keys new keys are refused (counted)."""

    def __init__(self, max_keys: int = 65_536) -> None:
        if max_keys < 1:
            raise ValueError(f"max_keys must be >= 1, got {max_keys}")
        self.max_keys = max_keys
        self._items: OrderedDict[str, Any] = OrderedDict()
        self._cond = threading.Condition()
        self._closed = False
        self.refused = 0

    def offer(self, key: str, value: Any) -> bool:
        """Set `key`'s pending value (keeping its place in line); False if refused/closed."""
        with self._cond:
            if self._closed:
                return False
            if key not in self._items and len(self._items) >= self.max_keys:
                self.refused += 1
                return False
            self._items[key] = value
            self._cond.notify()
        return True

    def take(self, timeout: float | None = None) -> tuple[str, Any] | None:
        """The oldest pending (key, newest value); None on timeout or close."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                return None
            if self._closed:
                return None
            return self._items.popitem(last=False)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
