"""SCHED_FIFO reaches the threads that carry a 100 Hz path (Zenoh's own, a Node's workers)
and never a child process (shared.realtime). Skipped where FIFO is not allowed."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from shared.realtime import (
    apply_realtime_priority,
    background_priority,
    normal_priority,
    realtime_section,
    running_realtime,
)


@pytest.fixture
def fifo():
    with realtime_section(10) as granted:
        if not granted:
            pytest.skip("SCHED_FIFO is not allowed on this host")
        yield


def test_threads_started_later_inherit_fifo(fifo) -> None:
    seen: list[bool] = []
    t = threading.Thread(target=lambda: seen.append(running_realtime()))
    t.start()
    t.join()
    assert seen == [True]  # SCHED_RESET_ON_FORK made this False: Linux resets new threads too


_ZENOH_PROBE = """
import os, sys
from pathlib import Path
from shared.realtime import try_realtime_priority
from shared.transport import ZenohSettings, open_session
assert try_realtime_priority(10)
import time
session = open_session(ZenohSettings(connect=(sys.argv[1],)))
deadline = time.monotonic() + 5  # the link's rx/tx threads start just after the open returns
while True:
    found = {}
    for task in Path("/proc/self/task").iterdir():
        name = (task / "comm").read_text().strip()
        if name.startswith(("rx-", "tx-")):
            found[name] = os.sched_getscheduler(int(task.name)) == os.SCHED_FIFO
    if found or time.monotonic() > deadline:
        break
    time.sleep(0.05)
for name, fifo in found.items():
    print(name, fifo)
session.close()
"""


def test_zenoh_threads_of_a_session_opened_at_fifo_run_fifo(fifo, zenoh_router) -> None:
    # a fresh process: Zenoh's runtime threads are made once per process, at its first session
    with normal_priority():
        out = subprocess.run([sys.executable, "-c", _ZENOH_PROBE, zenoh_router.endpoint],
                             capture_output=True, text=True, timeout=60, check=True,
                             cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    threads = dict(line.split() for line in out.stdout.splitlines())
    assert threads and set(threads.values()) == {"True"}, threads


def test_children_start_normal_and_the_parent_keeps_fifo(fifo) -> None:
    probe = [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"]
    with normal_priority():
        assert not running_realtime()
        child = subprocess.run(probe, capture_output=True, text=True, check=True)
    assert int(child.stdout) == os.SCHED_OTHER
    assert running_realtime()


def test_a_process_that_did_not_ask_drops_an_inherited_fifo(fifo) -> None:
    assert apply_realtime_priority(0) is False
    assert not running_realtime()
    assert apply_realtime_priority(10) is True and running_realtime()


def test_background_priority_lowers_every_thread_of_a_started_child() -> None:
    """The recorder child starts at normal priority and is lowered to nice 19 once running:
    every thread it already has (Linux niceness is per thread), not only its main one."""
    code = (
        "import threading, time\n"
        "threading.Thread(target=time.sleep, args=(10,), daemon=True).start()\n"
        "print('started', flush=True)\n"
        "time.sleep(10)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "started"
        tasks = sorted(Path(f"/proc/{child.pid}/task").iterdir())
        assert len(tasks) >= 2
        background_priority(child.pid)
        assert all(os.getpriority(os.PRIO_PROCESS, int(t.name)) == 19 for t in tasks)
    finally:
        child.kill()
        child.wait(5)
