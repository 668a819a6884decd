"""How often the host itself fails to run a thread on time: the floor under every 100 Hz loop.

A probe process that does nothing but sleep 1 ms at a time, at a SCHED_FIFO priority above the
chain's, counts the wakes that came late. No work of ours can delay it, so a late wake is the
host's (on a VM: the hypervisor not running this vCPU; steal time is accounted only in 10 ms
ticks, so /proc/stat often shows none). Measured on this 2-core VM, 60 s, 2026-12-15: 14 wakes
more than 5 ms late idle (max 13.8 ms), 33 with a CPU hog on one core (max 18.1 ms). A robot
tick lost at the same moment as a probe stall is the host's, not flextrack's.

    probe = HostStallProbe.start(seconds=70, priority=21)
    ...                                     # the run to explain
    report = probe.stop()                   # {"late_over_5ms": ..., "max_late_ms": ...}

Which lost ticks of a run followed a stall is science (science/realtime.py attribute_to_host).
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from dataclasses import dataclass

from shared.realtime import normal_priority

PROBE_CODE = """
import json, os, sys, time
seconds, priority = float(sys.argv[1]), int(sys.argv[2])
fifo = False
if priority > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except (OSError, AttributeError):
        pass
end = time.monotonic() + seconds
late, stalls, wakes = [], [], 0
try:
    while time.monotonic() < end:
        due = time.monotonic() + 0.001
        time.sleep(0.001)
        over = time.monotonic() - due
        wakes += 1
        if over > 0.002:
            late.append(over)
            if over > 0.005:
                stalls.append([time.time() - over, over])
except KeyboardInterrupt:
    pass
print(json.dumps({"fifo": fifo, "wakes": wakes, "late": late, "stalls": stalls}), flush=True)
"""


def summarise(raw: dict) -> dict:
    """The probe's counts: wakes later than 5 / 10 / 20 ms, the worst, and when (time.time())."""
    late_ms = [1e3 * x for x in raw["late"]]
    return {
        "probe_fifo": raw["fifo"],
        "wakes": raw["wakes"],
        "late_over_5ms": sum(x > 5 for x in late_ms),
        "late_over_10ms": sum(x > 10 for x in late_ms),
        "late_over_20ms": sum(x > 20 for x in late_ms),
        "max_late_ms": max(late_ms, default=0.0),
        "stalls": [[round(t, 3), round(1e3 * d, 1)] for t, d in raw["stalls"]],
    }


@dataclass
class HostStallProbe:
    proc: subprocess.Popen
    _result: dict | None = None
    _stopped: bool = False

    @classmethod
    def start(cls, seconds: float, priority: int) -> HostStallProbe:
        """A probe for at most `seconds` (it ends by itself); FIFO `priority` (0: normal)."""
        with normal_priority():  # it asks for its own priority, so it never inherits ours
            proc = subprocess.Popen(
                [sys.executable, "-c", PROBE_CODE, str(float(seconds)), str(int(priority))],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
        return cls(proc)

    def stop(self, timeout: float = 5.0) -> dict | None:
        """Its summary, or None if the probe failed (a second call returns the first's)."""
        if self._stopped:
            return self._result
        self._stopped = True
        with contextlib.suppress(ProcessLookupError):
            self.proc.send_signal(2)  # SIGINT: it prints what it saw and exits
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            return None
        with contextlib.suppress(ValueError, IndexError, KeyError):
            self._result = summarise(json.loads(out.strip().splitlines()[-1]))
        return self._result
