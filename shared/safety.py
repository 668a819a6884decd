"""The robot contract's safety filter, as a real robot driver has one: pure, no Zenoh, no
physics. The emulator and the RR bridge both run this one filter (docs/protocol.md).

Commands are *submitted* (validated, sequence-checked, remembered as the target) and once
per 100 Hz tick the filter *steps*, producing the setpoint the servo actually gets:

- wrong length, NaN or inf: `CommandRejected` is raised and nothing changes;
- a command whose sequence number is not newer than the last accepted one is dropped
  (FLAG_STALE_DROPPED on the next tick), as Robot Raconteur's abstract robot driver does;
- the target is clamped to [lower, upper] (FLAG_CLAMPED);
- the setpoint moves at most velocity_limit / rate_hz per tick towards the target
  (FLAG_RATE_LIMITED); a target that needs several ticks is approached over several ticks;
- in real-time mode (`step(now=...)`) with no command for `watchdog_timeout_s` the setpoint
  holds where it is (FLAG_WATCHDOG_HOLD); the sequence check restarts once, on entering
  the hold, so a new client may start from any seq. Only an accepted command ends the hold
  and sets the new last seq, so from then on the sequence check is back in force. (The
  RR bridge's former copy reset the seq on every held tick instead; no command can be
  accepted in between without ending the hold, so the two behaved alike: this one is kept
  because it states the rule. Limit: commands carry no client id, so a packet of the old
  stream delayed past the whole hold counts as a new stream's first command.)

`step` returns what was applied (like lerobot's `send_action`), so callers always know
what the robot really got.

    >>> f = CommandFilter(arm.lower, arm.upper, arm.velocity_limit, rate_hz=100.0)
    >>> f.reset(arm.home)
    >>> f.submit(arm.home + 1.0, seq=1)
    >>> out = f.step()            # out.position moved by velocity_limit / 100, flags say so
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from shared.errors import FlextrackError
from shared.messages import FLAG_CLAMPED, FLAG_RATE_LIMITED, FLAG_STALE_DROPPED, FLAG_WATCHDOG_HOLD

# A command's seq may run at most this far past the last one: a client's counter moves by one
# per command (a jump is commands lost on the way, a few at most). One far jump taken as the
# new last seq would make every later command of the stream stale until a reset or a hold.
MAX_SEQ_JUMP = 1_000_000
SEQ_LIMIT = 2**63  # seq is an int64 on the wire and in every log


class CommandRejected(FlextrackError, ValueError):
    """A command that must never reach the robot (wrong length, NaN, inf)."""


class Applied(NamedTuple):
    """What the safety layer let through at one tick (unpacks as position, flags, seq)."""

    position: np.ndarray  # setpoint handed to the servo, rad
    flags: int  # FLAG_* bits
    command_seq: int  # seq of the command this setpoint comes from (-1: none yet)


class CommandFilter:
    """Clamp, rate-limit, sequence-check and watchdog joint position commands."""

    def __init__(
        self,
        lower: np.ndarray,
        upper: np.ndarray,
        velocity_limit: np.ndarray,
        rate_hz: float = 100.0,
        watchdog_timeout_s: float = 0.2,
    ):
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.max_step = np.asarray(velocity_limit, dtype=float) / rate_hz  # rad per tick
        self.dof = len(self.lower)
        if not (self.upper.shape == self.max_step.shape == (self.dof,)):
            raise ValueError("lower, upper and velocity_limit need one value per joint")
        if np.any(self.upper < self.lower) or np.any(self.max_step <= 0):
            raise ValueError("need lower <= upper and velocity_limit > 0 for every joint")
        self.watchdog_timeout_s = watchdog_timeout_s
        self.reset((self.lower + self.upper) / 2)

    def reset(self, position: np.ndarray) -> None:
        """Forget targets and sequence numbers; the setpoint is `position` (clamped)."""
        position = self.validate(position)
        self.applied = np.clip(position, self.lower, self.upper)
        self._target: np.ndarray | None = None
        self._target_flags = 0
        self._target_seq = -1
        self.last_seq: int | None = None
        self.last_command_time: float | None = None
        self._stale_pending = False
        self.holding = False

    def restart_sequence(self) -> None:
        """Accept any seq next (a new client session); targets and setpoint are kept."""
        self.last_seq = None

    def validate(self, position: np.ndarray) -> np.ndarray:
        """The command as a float vector, or CommandRejected saying what is wrong."""
        try:
            q = np.asarray(position, dtype=float)
        except (TypeError, ValueError) as exc:
            raise CommandRejected(f"command is not numeric: {exc}") from exc
        if q.shape != (self.dof,):
            raise CommandRejected(f"command must have {self.dof} joint values, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            bad = [i for i in range(self.dof) if not np.isfinite(q[i])]
            raise CommandRejected(f"command has NaN/inf at joint indices {bad}")
        return q

    def submit(
        self, position: np.ndarray, seq: int | None = None, now: float | None = None
    ) -> bool:
        """Offer a command; False if it was dropped as stale. `now` (s) feeds the watchdog."""
        q = self.validate(position)
        if seq is not None:
            self._check_seq(seq)
        if seq is not None and self.last_seq is not None and seq <= self.last_seq:
            self._stale_pending = True
            return False
        if seq is not None:
            self.last_seq = seq
        clamped = np.clip(q, self.lower, self.upper)
        self._target = clamped
        self._target_flags = FLAG_CLAMPED if np.any(clamped != q) else 0
        self._target_seq = -1 if seq is None else seq
        self.last_command_time = now
        self.holding = False
        return True

    def _check_seq(self, seq: int) -> None:
        """CommandRejected for a seq out of int64 or too far past the last one (it would
        make the stream's later commands stale), leaving the last seq as it was."""
        if not 0 <= seq < SEQ_LIMIT:
            raise CommandRejected(f"seq {seq} is outside 0..2^63-1")
        if self.last_seq is not None and seq - self.last_seq > MAX_SEQ_JUMP:
            raise CommandRejected(
                f"seq {seq} jumps {seq - self.last_seq} past the last one ({self.last_seq}); "
                f"at most {MAX_SEQ_JUMP}"
            )

    def step(self, now: float | None = None) -> Applied:
        """The setpoint for this tick. `now` (s) enables the watchdog (real-time mode)."""
        flags = FLAG_STALE_DROPPED if self._stale_pending else 0
        self._stale_pending = False
        timed_out = now is not None and (
            self.last_command_time is None or now - self.last_command_time > self.watchdog_timeout_s
        )
        if timed_out:
            if not self.holding:  # a new stream may restart its sequence numbers
                self.last_seq = None
            self.holding = True
            self._target = None
            return Applied(self.applied.copy(), flags | FLAG_WATCHDOG_HOLD, self._target_seq)
        if self._target is not None:
            delta = self._target - self.applied
            limited = np.clip(delta, -self.max_step, self.max_step)
            if np.any(limited != delta):
                flags |= FLAG_RATE_LIMITED
            self.applied = self.applied + limited
            flags |= self._target_flags
        return Applied(self.applied.copy(), flags, self._target_seq)
