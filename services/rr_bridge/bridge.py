"""The bridge's logic, transport-free: one `tick()` per 100 Hz period reads the arm, picks
the setpoint (real-time command through the safety filter, or the next row of a motion),
commands the arm and returns the JointState to publish.

Motions are what the queryables need on a real arm, played in real time by the same tick:
`robot/step` = one row (reply one tick later), `robot/trajectory` = its rows at 100 Hz
(row i's response is the state read one tick after row i was sent), `robot/reset` and a
trajectory's start = a slow move at `reset_speed`, then waiting until the arm is at rest.
While a motion plays, real-time commands are dropped; after it the arm holds its last
setpoint (watchdog hold) until a new real-time stream starts.

Faults (the robot contract's, shared/robot_endpoint.py): a read that raises (link lost, a call
past its deadline, the robot leaving position_command), a sample the adapter marks faulted
(e-stop, disabled, error, communication_failure, a robot-side timestamp that stopped) or an
arm that does not follow its setpoint (`HOLD_ERROR_RAD` from a held one, `MOTION_ERROR_RAD`
from a moving one, for `HOLD_ERROR_S`: an e-stop or a disable baxter_rr_bridge cannot report)
fault the endpoint: every command is refused with
the reason, every state is flagged FLAG_FAULT, a playing motion ends with the reason, and the
setpoint follows the measured pose, so a re-enabled arm holds where it is instead of driving
back to an old setpoint. A fault the robot reports clears when the robot is ready again and
the adapter re-entered position mode (`recover`), and a call that missed its deadline when
the next ones do; a lost link (closed connection) and a hold error latch until the bridge is
restarted.
"""

from __future__ import annotations

import collections
import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from services.rr_bridge.arm import ArmFault, RobotArm, Sample
from services.rr_bridge.config import BridgeConfig
from shared.errors import FlextrackError
from shared.feedforward_mode import FeedforwardPlayout, LinearFilter
from shared.messages import (
    FLAG_FEEDFORWARD_LATE,
    FLAG_STALE_STATE,
    FLAG_WATCHDOG_HOLD,
    FeedforwardCommand,
    JointState,
    now,
)
from shared.motion import slow_path  # one home: the emulator's real-time resets use it too
from shared.periodic import LoopStats, run_periodic
from shared.robot_description import ArmDescription
from shared.robot_endpoint import EndpointCore
from shared.safety import CommandFilter

log = logging.getLogger("flextrack.rr_bridge")

HOLD_ERROR_RAD = 0.25  # an arm this far from a setpoint it has held for HOLD_ERROR_S ...
HOLD_ERROR_S = 0.5  # ... is not following it: e-stopped or disabled (baxter_rr cannot say)
MOTION_ERROR_RAD = 0.5  # the same while the setpoint moves (a motion, a stream): it lags
FOLLOW_RAD = 0.02  # faulted: the held setpoint is moved to the measured pose this far away
RECOVER_EVERY_S = 0.2  # a faulted robot is asked to re-enter position mode this often


class MotionFailed(FlextrackError, RuntimeError):
    pass


@dataclass
class Motion:
    """Setpoint rows played one per tick, optionally followed by settling at the last row."""

    rows: np.ndarray  # N x J setpoints, rad (clamped and rate-limited when played)
    settle: bool = False  # then hold rows[-1] until at rest (or the settle timeout)
    # filled while playing ------------------------------------------------------------------
    position: list[np.ndarray] = field(default_factory=list)  # response of row i, rad
    velocity: list[np.ndarray] = field(default_factory=list)  # rad/s
    applied: list[np.ndarray] = field(default_factory=list)  # row i after safety, rad
    flags: list[int] = field(default_factory=list)
    settled: bool = False
    last_state: JointState | None = None
    done: threading.Event = field(default_factory=threading.Event)
    failed: str = ""  # why the motion ended early (a fault), "" when it played
    _next: int = 0
    _settle_ticks: int = 0


class Bridge:
    """Safety filter + motions around a `RobotArm`; thread-safe `submit` / `run`."""

    def __init__(
        self,
        arm: RobotArm,
        desc: ArmDescription,
        config: BridgeConfig,
        endpoint: EndpointCore | None = None,
    ):
        self.arm, self.desc, self.config = arm, desc, config
        self.endpoint = endpoint or EndpointCore(
            config.robot_id, "bridge", desc, config.rate_hz, config.lease_timeout_s
        )
        # the arm's own position-mode speed ratio bounds how fast it can follow: the filter
        # never asks for more (the standard Baxter driver's 0.3, baxter_rr's set ratio)
        self.speed_scale = float(getattr(arm, "speed_scale", 1.0))
        self.filter = CommandFilter(
            desc.lower, desc.upper, desc.velocity_limit * self.speed_scale, config.rate_hz,
            config.watchdog_timeout_s,
        )  # fmt: skip
        start = getattr(arm, "initial_setpoint", None)
        # hold the setpoint the arm had (else where it is): never jump at connect
        self.filter.reset(arm.read().position if start is None else start)
        self.tick_count = 0
        self.stale_count = 0  # ticks whose measurement was the previous tick's sample
        self.lease = self.endpoint.lease  # one commander at a time
        self._latched = False  # a fault only a restart clears (lost link, hold error)
        self._hold_error_ticks = 0
        self._last_bound = HOLD_ERROR_RAD  # the bound the arm broke (for the fault's reason)
        self._next_recover = -np.inf  # when to try `recover` next (tick time, s)
        self._last_q = self.filter.applied.copy()  # the last measured pose, for fault states
        self._fallback = False  # JointCommand.fallback of the current real-time target
        self._lock = threading.Lock()
        self._motions: collections.deque[Motion] = collections.deque()
        self._settle_limit = int(config.settle_timeout_s * config.rate_hz)
        # feedforward command mode: the law at this tick with the q read at its start
        self.playout = FeedforwardPlayout(len(desc.joint_names), config.rate_hz)
        self._ff_time = -np.inf  # monotonic arrival of the last FeedforwardCommand, s

    @property
    def busy(self) -> bool:
        return bool(self._motions)

    def submit(self, position: np.ndarray, seq: int, t: float, fallback: bool = False) -> bool:
        """A real-time command (raises CommandRejected); False if stale or a motion plays.
        The caller has checked the command lease."""
        with self._lock:
            if self._motions:
                return False
            self.playout.reset()  # a position command ends a feedforward stream
            accepted = self.filter.submit(position, seq, t)
            if accepted:
                self._fallback = bool(fallback)
            return accepted

    def submit_feedforward(self, cmd: FeedforwardCommand, t: float) -> bool:
        """A feedforward command (raises FeedforwardRejected); False if stale or a motion
        plays. After a watchdog hold an older index starts a new stream."""
        with self._lock:
            if self._motions:
                return False
            silent = t - self._ff_time > self.config.watchdog_timeout_s
            if silent and self.playout.active and cmd.index < self.playout.next_index:
                self.playout.reset()
            if not self.playout.submit(cmd):
                return False
            self._ff_time = t
            return True

    def set_feedforward_filter(self, linear: LinearFilter | None) -> None:
        """The linear q_f the playout falls back to when the learned one is late."""
        with self._lock:
            self.playout.set_filter(linear)

    def stop(self, hold: bool, source: str) -> None:
        """A StopCommand: a feedforward stream of `source` holds at the next tick, or resumes."""
        with self._lock:
            if not self._motions:
                self.playout.stop(source) if hold else self.playout.resume(source)

    def run(self, motion: Motion, timeout: float | None = None) -> Motion:
        """Queue `motion` for the tick loop and wait until it has played (MotionFailed on
        timeout: the arm then holds wherever the motion had brought it)."""
        n = len(motion.rows) + (self._settle_limit if motion.settle else 0)
        # late ticks are not made up, so a loaded host plays N rows in more than N periods
        timeout = timeout if timeout is not None else 2 * n / self.config.rate_hz + 5.0
        with self._lock:
            self._motions.append(motion)
            self.playout.reset()
        if not motion.done.wait(timeout) or motion.failed:
            with self._lock:
                if motion in self._motions:
                    self._motions.remove(motion)
                    self.filter.reset(self.filter.applied)
            raise MotionFailed(
                motion.failed
                or f"motion of {len(motion.rows)} rows did not finish in {timeout:.1f} s"
            )
        return motion

    def move_to(self, goal: np.ndarray) -> Motion:
        """Slow move to `goal` (a pose the endpoint core checked; clamped again here), then
        wait until at rest. The one place the bridge plays a reset motion."""
        goal = np.clip(np.asarray(goal, float), self.desc.lower, self.desc.upper)
        with self._lock:
            start = self.filter.applied.copy()
        rows = slow_path(start, goal, self.config.reset_speed, self.config.rate_hz)
        return self.run(Motion(rows=rows, settle=True))

    def skip_ticks(self, missed: int) -> None:
        """The loop missed `missed` periods (a stall): the arm held its setpoint meanwhile,
        and JointState.tick still counts them, so a subscriber tells a missed tick (tick gap)
        from a state lost on the way (seq gap)."""
        with self._lock:
            self.tick_count += missed

    def tick(self, t: float) -> JointState:
        """One period: read, choose the setpoint, command; the state to publish."""
        try:
            sample = self.arm.read()
        except Exception as exc:  # link lost, a call past its deadline, the robot refusing
            self._latched = self._latched or not _passing(exc)
            return self._fault_tick(t, _reason(exc), None)
        if self.endpoint.fault and not self._recovered(sample, t):
            return self._fault_tick(t, sample.fault or self.endpoint.fault, sample)
        if sample.fault:
            return self._fault_tick(t, sample.fault, sample)
        q, qd = sample.position, sample.velocity
        self._last_q = q
        with self._lock:
            self.tick_count += 1
            self.stale_count += not sample.fresh
            motion = self._motions[0] if self._motions else None
            if motion is not None and self._observe(motion, q, qd, sample.fresh):
                self._motions.popleft()
                self.filter.reset(self.filter.applied)  # hold; a new stream restarts seqs
                motion = self._motions[0] if self._motions else None
            if motion is not None:
                setpoint, flags, seq = self._play(motion)
            elif self.playout.active and t - self._ff_time <= self.config.watchdog_timeout_s:
                ff = self.playout.next_command(q, t)
                target = self.filter.applied if ff.target is None else ff.target  # None: hold
                self.filter.submit(target, None, self._ff_time)  # watchdog: last arrival
                setpoint, flags, _ = self.filter.step(t)
                flags, seq = flags | ff.flags, ff.index
            else:  # position commands; a silent feedforward stream is held by the watchdog
                setpoint, flags, seq = self.filter.step(t)
                flags |= FLAG_FEEDFORWARD_LATE if self._fallback else 0
            tick = self.tick_count
        if not sample.fresh:
            flags |= FLAG_STALE_STATE
        if self._not_following(q, setpoint, self._bound(motion)):
            return self._fault_tick(t, self._hold_error(q), sample)
        try:
            self.arm.command(setpoint)
        except Exception as exc:
            self._latched = self._latched or not _passing(exc)
            return self._fault_tick(t, _reason(exc), sample)
        state = self.endpoint.published(JointState(
            seq=0, stamp=now(), tick=tick, position=q, velocity=qd, applied=setpoint,
            flags=flags, command_seq=seq,
        ))  # fmt: skip
        if motion is not None:
            motion.last_state = state
        return state

    # faults ------------------------------------------------------------------------------
    def _bound(self, motion: Motion | None) -> float:
        """How far the arm may be from its setpoint: HOLD_ERROR_RAD while it holds one (a
        watchdog hold, or a motion settling at its last row), MOTION_ERROR_RAD while the
        setpoint moves (a motion's rows, a real-time stream: a flexible arm lags it)."""
        if motion is None:
            return HOLD_ERROR_RAD if self.filter.holding else MOTION_ERROR_RAD
        return HOLD_ERROR_RAD if motion._next > len(motion.rows) else MOTION_ERROR_RAD

    def _not_following(self, q: np.ndarray, setpoint: np.ndarray, bound: float) -> bool:
        """The arm has been farther than `bound` from its setpoint for HOLD_ERROR_S (e-stop or
        disable, which baxter_rr cannot report): also during a motion, so a collection that
        keeps the bridge busy with trajectories never records an e-stopped arm for long."""
        far = float(np.max(np.abs(q - setpoint))) > bound
        self._last_bound = bound
        self._hold_error_ticks = self._hold_error_ticks + 1 if far else 0
        if self._hold_error_ticks > HOLD_ERROR_S * self.config.rate_hz:
            self._latched = True
            return True
        return False

    def _hold_error(self, q: np.ndarray) -> str:
        err = float(np.max(np.abs(q - self.filter.applied)))
        return (
            f"the arm has been more than {self._last_bound:.2f} rad from its setpoint for "
            f"{HOLD_ERROR_S} s (now {err:.2f} rad): e-stopped or disabled? (re-enable it, then "
            "restart the bridge)"
        )

    def _recovered(self, sample: Sample, t: float) -> bool:
        """After a fault the robot reported: back in position mode (the adapter's
        `recover`, tried every RECOVER_EVERY_S, a blocking call), then once the robot reports
        nothing wrong, holding the measured pose (never an old setpoint) and the fault
        cleared. False while it cannot, and always when latched."""
        if self._latched:
            return False
        if t >= self._next_recover:
            self._next_recover = t + RECOVER_EVERY_S
            try:
                getattr(self.arm, "recover", lambda: None)()
            except Exception as exc:
                log.debug("not recovered yet: %s", exc)
                return False
            return False  # the next state shows whether it worked
        if sample.fault:
            return False
        with self._lock:
            self.filter.reset(sample.position)
            self._hold_error_ticks = 0
        self.endpoint.clear_fault()
        return True

    def _fault_tick(self, t: float, reason: str, sample: Sample | None) -> JointState:
        """Faulted: refuse commands, end motions with the reason, hold where the arm is."""
        self.endpoint.set_fault(reason)
        q = self._last_q if sample is None else sample.position
        qd = np.zeros_like(q) if sample is None else sample.velocity
        with self._lock:
            self.tick_count += 1
            while self._motions:
                m = self._motions.popleft()
                m.failed = f"motion stopped: robot faulted: {reason}"
                m.done.set()
            self.playout.reset()
            # the setpoint follows the arm (no drive back on re-enable), but only once it is
            # FOLLOW_RAD away: holding each measured pose would make a sagging arm creep down
            far = float(np.max(np.abs(q - self.filter.applied))) > FOLLOW_RAD
            self.filter.reset(q if far else self.filter.applied)
            tick, setpoint = self.tick_count, self.filter.applied.copy()
        if sample is not None:
            try:
                getattr(self.arm, "hold", self.arm.command)(setpoint)
            except Exception as exc:  # faulted already: the reason is logged
                log.debug("could not hold the faulted arm: %s", exc)
        flags = FLAG_WATCHDOG_HOLD | (FLAG_STALE_STATE if sample is None else 0)
        return self.endpoint.published(JointState(
            seq=0, stamp=now(), tick=tick, position=q, velocity=qd, applied=setpoint,
            flags=flags, command_seq=-1,
        ))  # fmt: skip

    def _play(self, m: Motion) -> tuple[np.ndarray, int, int]:
        row = m.rows[min(m._next, len(m.rows) - 1)]
        self.filter.submit(row, None, None)
        setpoint, flags, _ = self.filter.step(None)
        if m._next < len(m.rows):
            m.applied.append(setpoint)
            m.flags.append(flags)
        m._next += 1
        return setpoint, flags, -1

    def _observe(self, m: Motion, q: np.ndarray, qd: np.ndarray, fresh: bool) -> bool:
        """Record the response to the row sent last tick; True when the motion is over."""
        if 0 < m._next <= len(m.rows):
            m.position.append(q)
            m.velocity.append(qd)
            if not fresh:  # the response row's measurement is a repeated sample
                m.flags[len(m.position) - 1] |= FLAG_STALE_STATE
        if m._next < len(m.rows):
            return False
        if m.settle:
            at_rest = np.all(np.abs(q - m.rows[-1]) < self.config.settle_tolerance) and np.all(
                np.abs(qd) < self.config.settle_velocity
            )
            m._settle_ticks += 1
            if not at_rest and m._settle_ticks < self._settle_limit:
                return False
            m.settled = bool(at_rest)
        m.done.set()
        return True


def _passing(exc: BaseException) -> bool:
    """A fault that may clear: one the robot reported, or a call past its deadline (a slow
    server or host: the server holds the last setpoint meanwhile, and the next read says
    where the arm is). A closed connection, or anything else, is a lost link: latched."""
    return isinstance(exc, ArmFault | TimeoutError) or "Timeout" in type(exc).__name__


def _reason(exc: BaseException) -> str:
    if isinstance(exc, ArmFault):
        return str(exc)
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if _passing(exc):
        return f"a robot call missed its deadline ({type(exc).__name__}: {text})"
    return f"link to the robot lost ({type(exc).__name__}: {text})"


def run_loop(bridge: Bridge, publish, stopping, rate_hz: float) -> None:
    """Tick at `rate_hz` until `stopping()`; `publish(state)` after every tick. Late ticks
    are not made up (a real arm must not get a burst of setpoints)."""
    stats = LoopStats()
    skipped = 0

    def work(_k: int, now: float) -> None:
        nonlocal skipped
        if stats.skipped > skipped:
            log.warning("tick %d: %d ticks skipped after a stall", bridge.tick_count,
                        stats.skipped - skipped)  # fmt: skip
            bridge.skip_ticks(stats.skipped - skipped)
            skipped = stats.skipped
        publish(bridge.tick(now))

    run_periodic(work, 1.0 / rate_hz, stopping, max_catch_up=1, record_work=False, stats=stats,
                 name="bridge")  # fmt: skip
