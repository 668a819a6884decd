"""The bridge's safety filter (the emulator's contract, reimplemented: services do not
import each other). Pure: no Robot Raconteur, no Zenoh.

submit(q, seq, now) validates and remembers a target; step(now) returns the setpoint for
this tick: clamped to the joint limits, moved at most velocity_limit / rate per tick, held
(FLAG_WATCHDOG_HOLD) when no command came for the watchdog timeout; stale seqs are dropped
(FLAG_STALE_DROPPED) and the sequence restarts after a hold.
"""

from __future__ import annotations

import numpy as np

from shared.messages import FLAG_CLAMPED, FLAG_RATE_LIMITED, FLAG_STALE_DROPPED, FLAG_WATCHDOG_HOLD


class CommandRejected(ValueError):
    """Wrong length, NaN or inf: such a command never reaches the arm."""


class SafetyFilter:
    def __init__(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        rate_hz: float,
        watchdog_timeout_s: float,
    ):
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.max_step = np.asarray(velocity_limit, float) / rate_hz  # rad per tick
        self.watchdog_timeout_s = watchdog_timeout_s
        self.reset(np.clip(np.zeros_like(self.lower), self.lower, self.upper))

    def reset(self, position: np.ndarray) -> None:
        """Setpoint := position (clamped); forget target, sequence and watchdog."""
        self.applied = np.clip(np.asarray(position, float), self.lower, self.upper)
        self.target: np.ndarray | None = None
        self.target_flags, self.target_seq = 0, -1
        self.last_seq: int | None = None
        self.last_time: float | None = None
        self.stale = False

    def validate(self, position: np.ndarray) -> np.ndarray:
        q = np.asarray(position, dtype=float)
        if q.shape != self.lower.shape:
            raise CommandRejected(f"expected {len(self.lower)} joint values, got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise CommandRejected("command contains NaN or inf")
        return q

    def submit(self, position: np.ndarray, seq: int | None, now: float | None) -> bool:
        """Offer a command (raises CommandRejected); False if dropped as stale."""
        q = self.validate(position)
        if seq is not None and self.last_seq is not None and seq <= self.last_seq:
            self.stale = True
            return False
        self.last_seq = seq if seq is not None else self.last_seq
        self.target = np.clip(q, self.lower, self.upper)
        self.target_flags = FLAG_CLAMPED if np.any(self.target != q) else 0
        self.target_seq = -1 if seq is None else seq
        self.last_time = now
        return True

    def step(self, now: float | None) -> tuple[np.ndarray, int, int]:
        """(setpoint, flags, command_seq) for this tick; `now` None disables the watchdog."""
        flags = FLAG_STALE_DROPPED if self.stale else 0
        self.stale = False
        if now is not None and (
            self.last_time is None or now - self.last_time > self.watchdog_timeout_s
        ):
            self.target, self.last_seq = None, None  # a new stream may restart its seqs
            return self.applied.copy(), flags | FLAG_WATCHDOG_HOLD, self.target_seq
        if self.target is not None:
            delta = self.target - self.applied
            limited = np.clip(delta, -self.max_step, self.max_step)
            if np.any(limited != delta):
                flags |= FLAG_RATE_LIMITED
            self.applied = self.applied + limited
            flags |= self.target_flags
        return self.applied.copy(), flags, self.target_seq
