"""The robot contract's feedforward command mode: the paper's control law, run at the robot.

    q_c(n) = q_f(n) - k (q - q_d(n - 1))        (paper eq. ff+fb; baseline: q_f = q_d)

q is the freshest measured position when the robot prepares tick n: the response to the
command of index n - 1. `feedback_command` is the one home of this law: the robot endpoints
(emulator, RR bridge) run it inside `FeedforwardPlayout`, and the coordinator runs the very
same function for endpoints that lack this mode and for offline (lockstep) tracking.

A client streams `FeedforwardCommand`s (shared/messages.py) on keys.robot_feedforward:
q_d(n) as soon as it is known (feedforward=None), then q_f(n) when the BRNN has produced it.
The endpoint buffers them by index and, once per tick of its own clock, plays the index that
is due, so the network, the inference service and the coordinator may jitter by up to the
playout delay without costing anything:

- timing: the stream's first command (index n0) anchors it: index n is applied at tick
  t0 + (n - n0) + delay, t0 the first tick after that command arrived; ticks are counted
  on the endpoint's clock (`now`, rounded to its period), so a tick the endpoint missed skips
  its index instead of delaying every later one;
- late: q_f(n) missing at its tick -> the robot's own linear filter (`LinearFilter`, set by
  the client with a FeedforwardFilter before its stream) on the q_d window it holds,
  FLAG_FEEDFORWARD_LATE | FLAG_FEEDFORWARD_LINEAR; with no filter, the baseline law with
  q_f = q_d(n), FLAG_FEEDFORWARD_LATE. Each tick counts at its level: learned, linear, none;
- missing: q_d(n) missing too -> the previous setpoint is held, FLAG_FEEDFORWARD_LATE;
- stale: an index already played, or one more than `capacity` ahead, is dropped and counted;
- stopped: `stop()` (a StopCommand: the operator let go) holds the pose measured at the next
  tick, law and q_f off, FLAG_STOPPED, while the buffer keeps being consumed at its clock, so
  the stop overtakes the reference delay; `resume()` ends the hold when the sample that
  arrives with it is due (`delay` ticks later), so motion restarts on the reference.

Limit: the anchor is fixed for a stream, so a client clock running at a different rate
than the robot's drifts the buffer (1 tick per 20 000 at 50 ppm: minutes of margin for
D >= 2 ticks); on one host both run on the same monotonic clock.

    playout = FeedforwardPlayout(joints=7)
    playout.set_filter(LinearFilter.from_message(spec, 7))  # optional: the linear fallback
    playout.submit(cmd)                              # subscriber thread, under the lock
    target = playout.next_command(q_measured, now)   # once per tick; None: hold the setpoint
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.errors import FlextrackError
from shared.messages import (
    FLAG_FEEDFORWARD_LATE,
    FLAG_FEEDFORWARD_LINEAR,
    FLAG_STOPPED,
    FeedforwardCommand,
    FeedforwardFilter,
)

MAX_GAIN = 1.0  # k above 1 over-corrects a position servo every tick (the loop oscillates)
MAX_DELAY_TICKS = 500  # 5 s at 100 Hz: a longer playout delay is a client bug
MAX_FILTER_WINDOW = 256  # taps per joint pair of a FeedforwardFilter (the FIR uses 50)
MAX_TAP = 1e6  # |tap| and |bias| bound: a larger value is a corrupt filter, not a model
FILTER_KINDS = ("fir",)  # FeedforwardFilter.kind values this endpoint runs
MAX_MEMORY_CHANNELS = 16  # slow-past averages per joint (the models use 3)
MAX_MEMORY_S = 60.0  # s, the longest time constant of an average


def feedback_command(q_f_next: np.ndarray, q: np.ndarray, q_d: np.ndarray, k: float) -> np.ndarray:
    """One tick of the control law: q_c(t+1) = q_f(t+1) - k (q(t) - q_d(t)), rad."""
    return q_f_next - k * (q - q_d)


class FeedforwardRejected(FlextrackError, ValueError):
    """A feedforward command that must not reach the buffer (shape, gain, delay, index)."""


@dataclass(frozen=True)
class LinearFilter:
    """q_f(n) = bias + sum_t taps[:, t, :] @ (q_d(n + t - anchor) - in_mean)
                     + sum_k memory_taps[:, k, :] @ (m_k(n - anchor) - in_mean):
    a linear filter over a window of the reference around n and (optionally) the reference's
    slow past, exponential averages m_k (FeedforwardFilter's form, "fir"). The robot runs it
    on the q_d it holds when the learned q_f(n) is late: microseconds per tick."""

    taps: np.ndarray  # (J, T, J): output joint, window row, input joint
    bias: np.ndarray  # (J,) rad
    in_mean: np.ndarray  # (J,) rad
    anchor: int  # window row of sample n
    memory_taps: np.ndarray | None = None  # (J, K, J)
    decay: np.ndarray | None = None  # (K,) a_k = exp(-1 / (tau_k rate)) of the averages
    client: str = ""  # whose streams it serves ("" : any)
    model: str = ""

    @property
    def window(self) -> int:
        return self.taps.shape[1]

    @classmethod
    def from_message(cls, msg: FeedforwardFilter, joints: int) -> LinearFilter | None:
        """The validated filter (None: the message clears it); FeedforwardRejected else."""
        if msg.kind not in FILTER_KINDS:
            raise FeedforwardRejected(
                f"filter kind must be one of {FILTER_KINDS}, got {msg.kind!r}"
            )
        if msg.taps is None:
            return None
        taps, bias, mean = (np.asarray(a, float) for a in (msg.taps, msg.bias, msg.in_mean))
        T = taps.shape[1] if taps.ndim == 3 else 0
        if taps.shape != (joints, T, joints) or not 1 <= T <= MAX_FILTER_WINDOW:
            raise FeedforwardRejected(
                f"taps must be ({joints}, T, {joints}) with 1 <= T <= {MAX_FILTER_WINDOW}, "
                f"got {taps.shape}"
            )
        for what, v in (("bias", bias), ("in_mean", mean)):
            if v.shape != (joints,) or not np.all(np.isfinite(v)):
                raise FeedforwardRejected(f"{what} must be {joints} finite values (rad)")
        _check_taps(taps, bias)
        if not 0 <= msg.anchor < T:
            raise FeedforwardRejected(f"anchor must be in [0, {T}), got {msg.anchor}")
        memory_taps, decay = _memory(msg, joints)
        return cls(taps, bias, mean, int(msg.anchor), memory_taps, decay, msg.client, msg.model)

    def apply(self, window: np.ndarray, memory: np.ndarray | None = None) -> np.ndarray:
        """q_f (J,) from the reference window (T, J), rad, row `anchor` sample n, and the
        averages m_k(n - anchor) (K, J) when the filter reads them."""
        q_f = self.bias + np.einsum("otj,tj->o", self.taps, window - self.in_mean)
        if self.memory_taps is not None:
            q_f = q_f + np.einsum("okj,kj->o", self.memory_taps, memory - self.in_mean)
        return q_f


def _check_taps(*arrays: np.ndarray) -> None:
    for a in arrays:
        if not (np.all(np.isfinite(a)) and np.abs(a).max(initial=0.0) <= MAX_TAP):
            raise FeedforwardRejected(f"taps and bias must be finite and within +-{MAX_TAP:g}")


def _memory(msg: FeedforwardFilter, joints: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(memory_taps, decay) of a message, validated; (None, None) without memory."""
    if msg.memory_taps is None and msg.memory_s is None:
        return None, None
    if msg.memory_taps is None or msg.memory_s is None:
        raise FeedforwardRejected("memory_taps and memory_s come together")
    taps, taus = np.asarray(msg.memory_taps, float), np.asarray(msg.memory_s, float)
    K = len(taus)
    if taps.shape != (joints, K, joints) or not 1 <= K <= MAX_MEMORY_CHANNELS:
        raise FeedforwardRejected(
            f"memory_taps must be ({joints}, K, {joints}) with 1 <= K <= {MAX_MEMORY_CHANNELS} "
            f"= len(memory_s), got {taps.shape}"
        )
    _check_taps(taps)
    rate = float(msg.rate_hz)
    if not (np.all((taus > 0) & (taus <= MAX_MEMORY_S)) and 1.0 <= rate <= 10_000.0):
        raise FeedforwardRejected(
            f"memory_s must be in (0, {MAX_MEMORY_S:g}] s and rate_hz in [1, 10000], "
            f"got {taus.tolist()} at {rate}"
        )
    return taps, np.exp(-1.0 / (taus * rate))


@dataclass
class PlayoutStats:
    """Counters over every stream since the endpoint started, for RobotInfo parameters."""

    played: int = 0  # ticks that applied the law with the BRNN's q_f (level "learned")
    late: int = 0  # ticks without it (q_f missing): "linear" + "none"
    linear: int = 0  # ... of those, played with the robot's linear filter's q_f
    held: int = 0  # ticks with no q_d either: setpoint held
    stale: int = 0  # commands dropped: index already played or too far ahead
    stopped: int = 0  # ticks held by a stop (StopCommand), law off
    stops: int = 0  # stops that took effect

    def as_dict(self) -> dict[str, int]:
        return {f"feedforward_{k}": v for k, v in self.__dict__.items()}

    def levels(self) -> dict[str, int]:
        """Ticks per feedforward level: the learned q_f, the linear filter's, none (q_d)."""
        return {"learned": self.played, "linear": self.linear, "none": self.late - self.linear}


@dataclass
class TickCommand:
    """What the playout decided for one tick."""

    target: np.ndarray | None  # q_c to submit to the safety filter; None: hold the setpoint
    index: int  # reference index n played (-1: none yet)
    flags: int  # 0, FLAG_FEEDFORWARD_LATE, or that | FLAG_FEEDFORWARD_LINEAR; FLAG_STOPPED


@dataclass
class _Memory:
    """The causal exponential averages m_k of one stream's q_d, pushed in index order up to
    the index the filter reads (services/inference/memory.py's MemoryBank, the same rule:
    m_k(-1) = q_d(first)); an index the robot never got repeats the sample before it."""

    m: np.ndarray | None = None  # (K, J) through index `last`
    last: int | None = None
    x: np.ndarray | None = None  # the last sample pushed
    first: np.ndarray | None = None  # the stream's first sample: the averages before it

    def advance(self, upto: int, samples: dict[int, np.ndarray], decay: np.ndarray) -> None:
        if self.last is None and not samples:
            return
        start = min(samples) if self.last is None else self.last + 1
        if self.first is None:
            self.first = samples[start]
        for i in range(start, upto + 1):
            x = samples.get(i, self.x)
            if x is None:
                continue
            if self.m is None:
                self.m = np.tile(x, (len(decay), 1))
            self.m = decay[:, None] * self.m + (1.0 - decay[:, None]) * x
            self.x, self.last = x, i

    def averages(self, k: int, fallback: np.ndarray) -> np.ndarray:
        """m (K, J); before any sample is pushed, those of a stream at rest at its first."""
        if self.m is not None:
            return self.m
        return np.tile(fallback if self.first is None else self.first, (k, 1))


@dataclass
class _Entry:
    desired: np.ndarray
    feedforward: np.ndarray | None = None


@dataclass
class _Stop:
    """A stop's state: requested (held from the next tick), the pose, when it ends."""

    requested: bool = False
    pose: np.ndarray | None = None  # the q measured at the first held tick
    resume_tick: int | None = None  # the tick that plays the reference again

    def held(self, tick: int, q: np.ndarray) -> np.ndarray | None:
        """The pose to hold at `tick`, or None once the hold is over (or there is none)."""
        if not self.requested:
            return None
        if self.resume_tick is not None and tick >= self.resume_tick:
            self.requested, self.pose, self.resume_tick = False, None, None
            return None
        if self.pose is None:
            self.pose = np.array(q, dtype=float)
        return self.pose.copy()  # a constant setpoint: braking harder only rings (measured)


@dataclass
class FeedforwardPlayout:
    """By-index buffer and the law at the robot's tick. Not thread-safe: the endpoint calls
    it under the lock that guards its tick."""

    joints: int
    rate_hz: float = 100.0  # the endpoint's tick rate: `now` -> tick number
    capacity: int = 1024  # indices buffered ahead of the due one (10 s at 100 Hz)
    stats: PlayoutStats = field(default_factory=PlayoutStats)

    def __post_init__(self) -> None:
        self.filter: LinearFilter | None = None  # kept across streams until replaced
        self.reset()  # stats count over every stream since construction

    def set_filter(self, linear: LinearFilter | None) -> None:
        """The linear fallback for late ticks (None: baseline q_f = q_d); see LinearFilter."""
        if linear is not None and linear.taps.shape[0] != self.joints:
            raise FeedforwardRejected(f"filter must be for {self.joints} joints")
        self.filter = linear
        self._memory = _Memory()  # the averages start again with the new filter

    def reset(self) -> None:
        """End the stream: the next command starts a new one (re-anchored)."""
        self._entries: dict[int, _Entry] = {}
        self._past: dict[int, np.ndarray] = {}  # q_d of played indices the filter still needs
        self._memory = _Memory()  # the filter's slow-past averages of this stream's q_d
        self._client = ""
        self._tick = 0  # tick number of the next tick since the stream started
        self._first_tick_s: float | None = None  # `now` of the stream's first tick
        self._anchor: int | None = None  # index n is due at tick anchor + n + delay
        self._delay = 0
        self._next: int | None = None  # next index to play (None: nothing played yet)
        self._gain = 0.0
        self._previous_desired: np.ndarray | None = None
        self._stop = _Stop()
        self._source = ""  # the teleop whose StopCommands this stream obeys

    def stop(self, source: str) -> bool:
        """Hold the arm from the next tick on at the q measured then; False (nothing
        changes) unless a stream plays the q_d of `source`. A stop while held keeps the
        held pose."""
        if self._anchor is None or not source or source != self._source:
            return False
        self._stop.requested, self._stop.resume_tick = True, None
        return True

    def resume(self, source: str) -> None:
        """End a hold when the sample arriving now is due: `delay` ticks after the next."""
        if source == self._source and self._stop.requested and self._stop.resume_tick is None:
            self._stop.resume_tick = self._tick + self._delay

    @property
    def stopped(self) -> bool:
        return self._stop.requested

    @property
    def active(self) -> bool:
        return self._anchor is not None

    @property
    def next_index(self) -> int:
        """The next index to play (-1 before the first)."""
        return -1 if self._next is None else self._next

    @property
    def delay_ticks(self) -> int:
        return self._delay

    def validate(self, cmd: FeedforwardCommand) -> None:
        """Raise FeedforwardRejected for a command that must never be buffered."""
        for what, v in (("desired", cmd.desired), ("feedforward", cmd.feedforward)):
            if v is not None and (np.shape(v) != (self.joints,) or not np.all(np.isfinite(v))):
                raise FeedforwardRejected(f"{what} must be {self.joints} finite values (rad)")
        if not (np.isfinite(cmd.gain) and 0.0 <= cmd.gain <= MAX_GAIN):
            raise FeedforwardRejected(f"gain k must be in [0, {MAX_GAIN}], got {cmd.gain}")
        if not 0 <= cmd.delay <= MAX_DELAY_TICKS:
            raise FeedforwardRejected(f"delay must be 0..{MAX_DELAY_TICKS} ticks, got {cmd.delay}")
        if cmd.index < 0:
            raise FeedforwardRejected(f"index must be >= 0, got {cmd.index}")

    def submit(self, cmd: FeedforwardCommand) -> bool:
        """Buffer q_d(n) and/or q_f(n); False (counted) if stale or too far ahead. Raises
        FeedforwardRejected for malformed commands (nothing changes then)."""
        self.validate(cmd)
        n = int(cmd.index)
        if self._anchor is None:
            self._anchor, self._delay = self._tick - n, int(cmd.delay)
            self._source = str(cmd.source)
        due = self._next if self._next is not None else n
        if n < due or n - due > self.capacity:
            self.stats.stale += 1
            return False
        entry = self._entries.get(n)
        if entry is None:
            entry = self._entries[n] = _Entry(np.asarray(cmd.desired, float))
        else:
            entry.desired = np.asarray(cmd.desired, float)
        if cmd.feedforward is not None:
            entry.feedforward = np.asarray(cmd.feedforward, float)
        self._gain = float(cmd.gain)
        self._client = cmd.client
        return True

    def next_command(self, q: np.ndarray, now: float) -> TickCommand:
        """The target for the tick at time `now` (s, the endpoint's monotonic clock) from the
        freshest measured q (rad)."""
        if self._anchor is None:
            return TickCommand(None, -1, 0)
        if self._first_tick_s is None:
            self._first_tick_s = now
        # rounded: a tick late by less than half a period keeps its number
        tick = max(self._tick, round((now - self._first_tick_s) * self.rate_hz))
        self._tick = tick + 1
        n = tick - self._anchor - self._delay
        if self._next is None:
            first = min(self._entries, default=None)
            if first is None or n < first:
                return TickCommand(None, -1, 0)  # the reference has not started yet
            self._next = first
        for old in sorted(i for i in self._entries if i < n):
            entry = self._entries.pop(old)
            self._previous_desired = self._past[old] = entry.desired
        self._next = n + 1
        entry = self._entries.get(n)
        first_held = self._stop.requested and self._stop.pose is None
        hold = self._stop.held(tick, q)
        if hold is not None:
            self.stats.stopped += 1
            self.stats.stops += first_held
            if entry is not None:  # consumed: q_d(n) is q_d(n - 1) of the next law tick
                self._previous_desired = self._past[n] = self._entries.pop(n).desired
            self._forget_before(n)
            return TickCommand(hold, n, FLAG_STOPPED)
        if entry is None:
            self.stats.held += 1
            return TickCommand(None, n, FLAG_FEEDFORWARD_LATE)
        previous = entry.desired if self._previous_desired is None else self._previous_desired
        self._past[n] = entry.desired
        if self.filter is not None and self.filter.decay is not None:
            self._memory.advance(n - self.filter.anchor, self._past, self.filter.decay)
        q_f, flags = self._feedforward(n, entry)
        self._forget_before(n)
        target = feedback_command(q_f, np.asarray(q, float), previous, self._gain)
        return TickCommand(target, n, flags)

    def _feedforward(self, n: int, entry: _Entry) -> tuple[np.ndarray, int]:
        """q_f(n) at the best level available, and the tick's flags; counted."""
        if entry.feedforward is not None:
            self.stats.played += 1
            return entry.feedforward, 0
        self.stats.late += 1
        linear = self.filter
        if linear is None or (linear.client and linear.client != self._client):
            return entry.desired, FLAG_FEEDFORWARD_LATE
        self.stats.linear += 1
        memory = (
            self._memory.averages(len(linear.decay), entry.desired)
            if linear.decay is not None
            else None
        )
        q_f = linear.apply(self.window(n, linear), memory)
        return q_f, FLAG_FEEDFORWARD_LATE | FLAG_FEEDFORWARD_LINEAR

    def window(self, n: int, linear: LinearFilter) -> np.ndarray:
        """The q_d window (T, J) around n the filter reads: samples the robot holds (played
        ones, and those buffered ahead); a missing sample repeats its neighbour towards n
        (at a stream's start: the first sample, like the FIR's training windows)."""
        rows = np.empty((linear.window, self.joints))
        rows[linear.anchor] = self._entries[n].desired
        for t in range(linear.anchor - 1, -1, -1):  # the past, from n backwards
            past = self._past.get(n + t - linear.anchor)
            rows[t] = rows[t + 1] if past is None else past
        for t in range(linear.anchor + 1, linear.window):  # the future, from n forwards
            ahead = self._entries.get(n + t - linear.anchor)
            rows[t] = rows[t - 1] if ahead is None else ahead.desired
        return rows

    def _forget_before(self, n: int) -> None:
        keep = self.filter.anchor if self.filter is not None else 0
        for old in [i for i in self._past if i < n - keep]:
            del self._past[old]
