"""Real-time compensation logic (teleop study), free of Zenoh so it can be tested alone.

The BRNN needs T/2 future samples: q_f(a) is only available once q_d(a + T/2 - 1) has
arrived, so the loop tracks the desired trajectory delayed by `lookahead` = T/2 - 1 ticks
(0.24 s at 100 Hz for T = 50, the paper's figure). At tick t with reference index
a = t - lookahead:

    q_c = q_f(a) - k (q - q_d(a - 1))        q: the latest measured position

If q_f(a) has not arrived by the tick's deadline the tick falls back to the baseline
(q_f = q_d(a)) and the event is recorded; compensation resumes as soon as samples return.
The baseline run uses the same delayed reference, so both runs are compared on the same
signal.

`RealtimeRun` is one such run as the teleop study keeps it (record, q_d stream, timings, why it
ended); `attribute_to_host` says which of its lost ticks followed a host stall (the probe of
runs/host_stalls.py measured when the host froze).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.feedforward_mode import feedback_command


@dataclass
class RealtimeRecord:
    """Everything the loop saw and did, indexed by reference sample a."""

    desired: list[np.ndarray] = field(default_factory=list)  # q_d(a)
    feedforward: list[np.ndarray] = field(default_factory=list)  # q_f used at a
    command: list[np.ndarray] = field(default_factory=list)  # q_c sent for a
    actual: list[np.ndarray] = field(default_factory=list)  # q measured one tick after
    fallback: list[bool] = field(default_factory=list)  # True: q_f(a) missing, baseline used
    events: list[str] = field(default_factory=list)  # human-readable fallback / resume log
    # which q_d sample each row is (the teleop's tick), where known: runs of one stream
    # that lost different samples (a robot tick skipped on a loaded host) align on it
    index: list[int] = field(default_factory=list)
    # True: the robot held its pose on a stop (the operator let go), no law ran; rows with
    # no entry (the coordinator's own loop never holds) are False
    stopped: list[bool] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        n = len(self.actual)  # the last command may not have a measurement yet
        return {
            "desired": np.array(self.desired[:n]),
            "feedforward": np.array(self.feedforward[:n]),
            "command": np.array(self.command[:n]),
            "actual": np.array(self.actual[:n]),
            "fallback": np.array(self.fallback[:n], bool),
            "index": np.array(self.index[:n], dtype=np.int64),
            "stopped": np.array((self.stopped + [False] * n)[:n], bool),
        }


class CompensatedTracker:
    """The control law over a stream: feed desired samples in, ask for the tick's command."""

    def __init__(self, gain: float, lookahead: int, use_feedforward: bool = True):
        self.gain = gain
        self.lookahead = lookahead
        self.use_feedforward = use_feedforward
        self.desired: list[np.ndarray] = []
        self.feedforward: dict[int, np.ndarray] = {}
        self.record = RealtimeRecord()
        self._falling_back = False

    def add_desired(self, q_d: np.ndarray) -> int:
        """Append q_d(t); returns t."""
        self.desired.append(np.asarray(q_d, float))
        return len(self.desired) - 1

    def add_feedforward(self, index: int, q_f: np.ndarray) -> None:
        self.feedforward[index] = np.asarray(q_f, float)

    def reference_index(self) -> int:
        return len(self.desired) - 1 - self.lookahead

    def ready(self) -> bool:
        """q_f for this tick's reference sample is here (or not needed)."""
        a = self.reference_index()
        return a < 0 or not self.use_feedforward or a in self.feedforward

    def command(self, measured: np.ndarray) -> np.ndarray | None:
        """q_c for the newest tick, or None while the first `lookahead` samples fill the window
        (the arm then holds still at q_d(0))."""
        a = self.reference_index()
        if a < 0:
            return None
        q_d = self.desired[a]
        q_f = self.feedforward.pop(a, None) if self.use_feedforward else q_d
        missing = q_f is None
        if missing:
            q_f = q_d
            if not self._falling_back:
                self.record.events.append(f"sample {a}: no q_f, baseline feedback")
        elif self._falling_back:
            self.record.events.append(f"sample {a}: q_f back, compensation resumed")
        self._falling_back = missing
        previous = self.desired[a - 1] if a > 0 else q_d
        q_c = feedback_command(q_f, np.asarray(measured, float), previous, self.gain)
        if self.record.command:  # the measurement now is the response to the last command
            self.record.actual.append(np.asarray(measured, float))
        self.record.desired.append(q_d)
        self.record.feedforward.append(q_f)
        self.record.command.append(q_c)
        self.record.fallback.append(bool(missing and self.use_feedforward))
        return q_c

    def finish(self, measured: np.ndarray) -> None:
        """The measurement after the last command."""
        if len(self.record.actual) < len(self.record.command):
            self.record.actual.append(np.asarray(measured, float))


FAULTED = "robot faulted"  # RealtimeRun.ended of a run the robot's fault ended (`fault`: why)


@dataclass
class RealtimeRun:
    record: RealtimeRecord
    desired_stream: np.ndarray  # every q_d the teleop published, in order
    latency_ms: np.ndarray  # inference stream latency per sample (empty for baseline)
    mode: str = "coordinator"  # where the law ran: "robot" (feedforward mode) or "coordinator"
    delay_ticks: int = 0  # reference delay by design: lookahead L + slack D
    timing: dict = field(default_factory=dict)  # per-index timestamps (time.time(), s)
    lost: dict = field(default_factory=dict)  # samples lost per hop
    ended: str = ""  # why the run ended ("script", "duration", "Ctrl-C", "teleop gone", ...)
    robot_missed_ticks: int = 0  # robot ticks that ran no law (its loop stalled), not losses
    source: str = ""  # the teleop instance whose q_d was recorded
    stream_index: np.ndarray | None = None  # the teleop's tick of each desired_stream row
    host_stalls: dict | None = None  # the host stall probe over the run, when one ran
    # ticks per feedforward level the robot played (robot mode): the learned q_f, the robot's
    # linear filter's (the learned one late), none (q_f = q_d, or held without q_d)
    levels: dict = field(default_factory=dict)
    fault: str = ""  # the robot's fault, in one line, when one ended the run (ended FAULTED)

    def fallback_at(self) -> list[float]:
        """When each fallback tick was applied at the robot (robot mode; time.time() s)."""
        applied = self.timing.get("applied_stamp", {}) if self.mode == "robot" else {}
        # robot mode: the record has one row per applied index, in index order
        rows = zip(sorted(applied), self.record.fallback, strict=True) if applied else ()
        return [applied[n] for n, late in rows if late]


def after_host_stalls(
    times: list[float], host: dict | None, window_s: float, min_stalled_ms: float
) -> int:
    """How many of `times` (time.time() s) came after the probe lost at least
    `min_stalled_ms` in the `window_s` before: those are the host's, not the chain's. The sum
    counts, not the longest stall: in a freeze the VM runs in slivers, which the tiny probe
    gets first (a cluster of 6-18 ms probe stalls held a 100 Hz loop of ours 66 ms late)."""
    stalls = (host or {}).get("stalls", [])
    return sum(
        sum(ms for t, ms in stalls if 0.0 <= x - t <= window_s) >= min_stalled_ms for x in times
    )


def attribute_to_host(fallback_at: list[float], missed_at: list[float], host: dict | None) -> dict:
    """A real-time run's fallback ticks and robot missed-tick stretches (when they happened,
    time.time() s) that followed a host stall. A missed tick needs its loop 10 ms late: 5 ms
    of probe stalls within 0.1 s count. A fallback needs q_f later than the slack (50 ms at
    D = 5) somewhere in a chain that started up to ~0.1 s before: only 20 ms of probe stalls
    within 0.2 s count (that much came 0-3 times a minute here: chance coincidence ~1 %)."""
    return {
        "robot_missed_stretches": len(missed_at),
        "robot_missed_after_host_stall": after_host_stalls(missed_at, host, 0.1, 5.0),
        "fallback_ticks": len(fallback_at),
        "fallback_after_host_stall": after_host_stalls(fallback_at, host, 0.2, 20.0),
    }


def host_attribution(run: RealtimeRun) -> dict | None:
    """The run's fallback ticks and robot missed ticks that followed a host stall, if the
    stall probe ran beside it (runs/host_stalls.py)."""
    if run.host_stalls is None:
        return None
    return attribute_to_host(run.fallback_at(), run.timing.get("robot_missed_at", []),
                             run.host_stalls)  # fmt: skip
