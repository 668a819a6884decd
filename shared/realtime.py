"""Real-time scheduling for the 100 Hz paths (teleop loop, emulator tick, inference stream).

On a loaded 2-core host a normal-priority thread waits tens of ms for a core (measured,
issue 11: inference stream round trip p99 31 ms -> 12 ms with SCHED_FIFO under load). A
thread that sleeps between ticks and works ~1-3 ms per tick may run SCHED_FIFO safely; the
kernel's RT throttling (sched_rt_runtime_us) still leaves 5 % to everything else. Linux
applies the policy to the calling *thread*, and threads started later inherit it. A
service asks for it at process start (`apply_realtime_priority`, so Zenoh's own threads
and the Node's workers inherit it) and its batch threads opt out with
`drop_realtime_priority` (Node.serve does for non-real-time queryables: a lockstep
trajectory or an ILC must not run SCHED_FIFO for seconds). Processes would inherit it too:
a process is started inside `normal_priority()` (it begins as a normal process and asks for
itself), and `apply_realtime_priority(0)` takes an inherited FIFO away from one that did
not ask. SCHED_RESET_ON_FORK is not the tool: Linux applies it to every new task, threads
included, and with it only the main thread of a service ran FIFO (measured 2026-12-15 in the
inference service: Zenoh's rx/tx threads and the stream worker were SCHED_OTHER).

Python's garbage collector is the other source of long stalls: a full (generation 2)
collection walks every tracked object and holds the GIL throughout. In the inference
service, with torch and three models loaded, one took 192 ms during the first stream after
start (measured 2026-12-15, quiet machine: a 1-stream round trip of p99 122 ms, max 200 ms,
against p99 7 ms in the next runs). `settle_heap` ends a process's startup: collect once,
then freeze what is alive (gc.freeze), so later collections only walk objects made since.
`watch_gc_pauses` logs every collection longer than a threshold, so a stall can be told
from a GC pause in the log.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("flextrack.realtime")


@dataclass(eq=False)
class _GcPauseWatch:
    """The gc.callbacks entry of `watch_gc_pauses`: times every collection and logs (info: a
    service's log has it, the CLI's console does not) those longer than `threshold_s`,
    except the one `settle_heap` makes on purpose."""

    threshold_s: float = 0.005  # half a 100 Hz tick
    settling: bool = False  # settle_heap is collecting
    _started: float = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        took = time.perf_counter() - self._started
        if took > self.threshold_s and not self.settling:
            log.info("garbage collection (generation %d) held the GIL for %.1f ms",
                     info["generation"], took * 1e3)  # fmt: skip


_GC_WATCH = _GcPauseWatch()


def settle_heap(collect: bool = True) -> None:
    """Startup is over (models loaded, endpoints declared): collect the garbage once
    (`collect`; up to ~0.2 s with torch loaded, so never on a real-time path) and move every
    object alive now to the collector's permanent generation. Calling it again without
    `collect` (after a model reload, say) costs nothing measurable: it only moves lists."""
    t0 = time.perf_counter()
    if collect:
        _GC_WATCH.settling = True  # this collection is on purpose: not a pause to report
        try:
            gc.collect()
        finally:
            _GC_WATCH.settling = False
    gc.freeze()
    log.info("heap settled in %.0f ms: %d objects frozen out of later collections",
             (time.perf_counter() - t0) * 1e3, gc.get_freeze_count())  # fmt: skip


def watch_gc_pauses(threshold_s: float = _GcPauseWatch.threshold_s) -> None:
    """Log every garbage collection of this process longer than `threshold_s` (see
    _GcPauseWatch). Installed once per process; later calls change the threshold only."""
    _GC_WATCH.threshold_s = threshold_s
    if _GC_WATCH not in gc.callbacks:
        gc.callbacks.append(_GC_WATCH)


def running_realtime() -> bool:
    """True when the calling thread runs under SCHED_FIFO (see try_realtime_priority)."""
    try:
        return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
    except (AttributeError, OSError):
        return False


def drop_realtime_priority() -> None:
    """Back to SCHED_OTHER for the calling thread (a no-op for a normal thread)."""
    if running_realtime():
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def try_realtime_priority(priority: int) -> bool:
    """Ask the OS for SCHED_FIFO at `priority` (1-99) for the calling thread and the threads
    it starts afterwards; False (and a log line) where that is not allowed (not Linux, no
    CAP_SYS_NICE, a container without an RT budget): the caller then runs as a normal
    thread. Start processes inside `normal_priority()`."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        log.warning("real-time priority %d not granted (%s): running as a normal thread",
                    priority, exc)  # fmt: skip
        return False
    return True


def apply_realtime_priority(priority: int | None) -> bool:
    """A process's start: SCHED_FIFO at `priority` if given (see try_realtime_priority),
    else normal scheduling, even if the process inherited FIFO from its parent."""
    if priority:
        return try_realtime_priority(int(priority))
    drop_realtime_priority()
    return False


def background_priority(pid: int) -> None:
    """Process `pid` (a child of ours) at nice 19, every thread of it, the lowest CPU share
    that is never starved (SCHED_IDLE could starve it on a saturated host, so a recorder would
    never start or finish its file). For observers such as the recorder child: called once it
    has started (its imports at normal priority, a start within seconds on a loaded host),
    they then yield the CPU to the 100 Hz paths. Linux niceness is per thread, hence each
    task; a thread started later inherits it."""
    tids = [pid]
    with contextlib.suppress(OSError):  # no /proc, or the child has already exited
        tids = [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
    for tid in tids:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, tid, 19)


@contextlib.contextmanager
def normal_priority() -> Iterator[None]:
    """The calling thread at normal priority while inside, its own policy again after: start
    processes here, so a child (a service, a CPU hog, an ILC worker) never begins as FIFO."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):
        yield
        return
    drop_realtime_priority()
    try:
        yield
    finally:
        if policy != os.sched_getscheduler(0):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)


@contextlib.contextmanager
def realtime_section(priority: int | None) -> Iterator[bool]:
    """SCHED_FIFO for the calling thread (and the threads and Zenoh sessions it opens) while
    inside; normal again after. Yields whether it was granted."""
    granted = bool(priority) and try_realtime_priority(int(priority))
    try:
        yield granted
    finally:
        if granted:
            drop_realtime_priority()
