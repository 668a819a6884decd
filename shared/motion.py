"""Moves that a real arm can make: a bounded-velocity path between two poses (pure).

A robot endpoint asked to go to a pose while it runs in real time (a reset, a trajectory's
start) must not jump there in one sample: `slow_path` gives the rows, one per tick, of a
cosine blend whose peak joint speed is `speed` (rad/s, one value or one per joint), so no
step between two rows exceeds speed / rate_hz on any joint (the peak of the blend's slope).

    rows = slow_path(q_now, q_goal, 0.5 * arm.velocity_limit, 100.0)   # (N, J), rows[-1] == goal
"""

from __future__ import annotations

import numpy as np


def slow_path(
    start: np.ndarray, goal: np.ndarray, speed: float | np.ndarray, rate_hz: float
) -> np.ndarray:
    """Rows from start (excluded) to goal (included), rad, one per tick at `rate_hz`, with
    peak joint speed at most `speed` rad/s (scalar or per joint, > 0): a cosine blend."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    speed = np.broadcast_to(np.asarray(speed, float), start.shape)
    if np.any(speed <= 0) or not rate_hz > 0:
        raise ValueError("slow_path needs speed > 0 and rate_hz > 0")
    ticks = float(np.max(np.abs(goal - start) / speed)) * rate_hz * np.pi / 2  # peak = pi/2 avg
    n = max(1, int(np.ceil(ticks)))
    s = (1 - np.cos(np.linspace(0, np.pi, n + 1)[1:])) / 2
    return start + np.outer(s, goal - start)


def max_step(rows: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """The largest per-joint change between consecutive rows (from `start`, if given), rad."""
    rows = np.asarray(rows, float)
    if start is not None:
        rows = np.vstack([np.asarray(start, float), rows])
    return np.max(np.abs(np.diff(rows, axis=0)), axis=0) if len(rows) > 1 else np.zeros(0)
