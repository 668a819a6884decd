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
