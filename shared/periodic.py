"""The robot contract's clock: a drift-free periodic loop (no Zenoh); tick k is due at
t0 + k * period.

Every 100 Hz loop runs on this one helper: the robot endpoints' tick (emulator, RR bridge),
the teleop service, and the coordinator's real-time streams (teleop study, probe, bench).
It lives in shared/ because the tick schedule is part of the robot contract
(docs/protocol.md: state and commands at 100 Hz, a late tick is dropped, never burst), and
both sides of that contract, in different processes, must keep it the same way.

Sleeping "period after the previous tick" accumulates every tick's jitter; scheduling each
deadline from t0 keeps the long-run rate exact. A tick *misses* when its work finishes after
the next tick's due time (it did not fit its 10 ms slot). After a stall longer than
`max_catch_up` periods the loop skips the lost ticks rather than bursting through them,
since stale setpoints are worse than a gap; skipped ticks count as missed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("flextrack.periodic")


@dataclass
class LoopStats:
    """What the loop did. Durations are in s."""

    ticks: int = 0  # ticks whose work ran
    missed: int = 0  # ticks that finished after their slot ended, plus skipped ones
    skipped: int = 0  # ticks dropped after a stall
    max_late_s: float = 0.0  # worst start delay behind schedule
    late_s: float = 0.0  # start delay of the tick now running (work may read it)
    work_s: list[float] = field(default_factory=list)  # work time of each tick

    @property
    def miss_share(self) -> float:
        """Share of scheduled ticks that missed their deadline, 0..1."""
        total = self.ticks + self.skipped
        return self.missed / total if total else 0.0

    def summary(self) -> dict:
        out = {
            "ticks": self.ticks,
            "missed": self.missed,
            "skipped": self.skipped,
            "miss_share": self.miss_share,
            "max_late_ms": 1e3 * self.max_late_s,
        }
        if self.work_s:  # only when the loop recorded per-tick work times
            out["work_p50_ms"] = 1e3 * float(np.percentile(self.work_s, 50))
            out["work_p99_ms"] = 1e3 * float(np.percentile(self.work_s, 99))
        return out


def sleep_until(deadline_s: float, should_stop: Callable[[], bool]) -> None:
    """Sleep until time.monotonic() >= deadline_s, checking should_stop every 50 ms."""
    while True:
        remaining = deadline_s - time.monotonic()
        if remaining <= 0 or should_stop():
            return
        time.sleep(min(remaining, 0.05))


def run_periodic(
    work: Callable[[int, float], bool | None],
    period_s: float,
    should_stop: Callable[[], bool],
    duration_s: float | None = None,
    max_catch_up: int = 5,
    record_work: bool = True,
    stats: LoopStats | None = None,
    name: str = "",
) -> LoopStats:
    """Call work(tick_index, now_s) every period_s (monotonic clock) until should_stop(),
    duration_s elapses, or work returns True (done). `record_work=False` keeps memory flat
    for services that run for hours (work_s then stays empty). Pass `stats` to read it
    while the loop runs (e.g. stats.late_s inside work). `name` labels its log lines."""
    stats = LoopStats() if stats is None else stats
    t0 = time.monotonic()
    k = 0
    while not should_stop():
        due = t0 + k * period_s
        if duration_s is not None and due - t0 >= duration_s:
            break
        sleep_until(due, should_stop)
        if should_stop():
            break
        start = time.monotonic()
        late = start - due
        if late > max_catch_up * period_s:
            lost = int(late // period_s)
            # a stall this long is rare and matters: say when, so a log can be lined up
            # with what else ran then (a GC pause is logged by shared.realtime too)
            log.warning("periodic loop%s: tick %d started %.0f ms late, skipping %d ticks",
                        f" {name}" if name else "", k, late * 1e3, lost)  # fmt: skip
            stats.skipped += lost
            stats.missed += lost
            k += lost
            due = t0 + k * period_s
            late = start - due
        stats.late_s = late
        stats.max_late_s = max(stats.max_late_s, late)
        done = work(k, start)
        end = time.monotonic()
        stats.ticks += 1
        if record_work:
            stats.work_s.append(end - start)
        if end > due + period_s:
            stats.missed += 1
        k += 1
        if done:
            break
    return stats
