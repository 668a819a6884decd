"""The emulator as a Zenoh service: a thin adapter around `SeaArm` + `CommandFilter`.

Endpoints (keys in shared/keys.py, messages in shared/messages.py; J = 7 joints):

    robot_command     sub        JointCommand          real-time setpoints (any rate, newest wins)
    robot_feedforward sub        FeedforwardCommand    feedforward mode: the law at our tick
    robot_stop        sub        StopCommand           hold now / resume, ahead of the reference
    robot_state       pub 100 Hz JointState            measured q, q', applied setpoint, flags
    robot_step        queryable  JointCommand -> JointState          one tick, lockstep
    robot_trajectory  queryable  TrajectoryRequest -> TrajectoryResponse  N ticks, lockstep
    robot_reset       queryable  ResetRequest -> JointState          rest at a pose
    robot_info        queryable  InfoRequest -> RobotInfo            names, limits, parameters
    robot_lease       queryable  LeaseRequest -> LeaseGrant          the lease's secret token

Modes. The simulation is one object guarded by one lock. It starts in mode "realtime": a
drift-free 100 Hz wall-clock loop steps it and publishes `robot_state`; the newest
command received is the target, and with no command for the watchdog timeout the arm
holds its last setpoint (FLAG_WATCHDOG_HOLD). A reset while that loop runs moves the arm
to its pose along a bounded-velocity path, one row per published tick (shared/motion.py,
RESET_*), never in one sample, and once it has held there rests it exactly at the pose
(the residual is below one tick's velocity limit) and replies, as a reset without the loop.
Any step, trajectory or reset request switches to mode "lockstep": the wall-clock loop
stops stepping and publishing, and the robot only moves when asked, as fast as it can
(after a reset, the first step is tick 1).
The next real-time command switches back to "realtime". A FeedforwardCommand stream
(shared/feedforward_mode.py) also runs in "realtime": each tick plays the due index,
q_c = q_f(n) - k (q - q_d(n - 1)) with the q measured at the previous tick, and reports n
as the state's command_seq; a JointCommand, a reset or a lockstep request ends it. A silent
stream is held by the watchdog and resumes on its own clock (or restarts, if the next index
is an older one). Every command, including every trajectory row and every q_c of the law,
passes the same safety filter; bad requests get an ErrorReply and change
nothing, and the service keeps running.

The endpoint's shared rules (the keys, the command lease with its secret token, the pose
policy, faults, state numbering, RobotInfo) are shared/robot_endpoint.py's `EndpointCore`,
the same as the Robot Raconteur bridge's; this module supplies the motions (`play_*`,
`take_*`) and the 100 Hz tick.

Sequence numbers: within a session commands must have increasing `seq` (older or repeated
ones are dropped and flagged). A session ends with a reset, a trajectory request with
reset=True, a real-time watchdog hold, or a pause of more than the watchdog timeout
between lockstep steps; the next client may then start from any seq. Trajectory rows carry
no seq of their own.

`EmulatorCore` holds the logic with no transport (unit-testable); `EmulatorService` wires
it to a `shared.transport.Node`. See `__main__.py` for the command line.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from services.robot_emulator.config import EmulatorConfig
from services.robot_emulator.sea_arm import SeaArm
from shared.codec import encode
from shared.feedforward_mode import (
    FeedforwardPlayout,
    FeedforwardRejected,
    LinearFilter,
    TickCommand,
)
from shared.messages import (
    FLAG_FEEDFORWARD_LATE,
    FLAG_STALE_STATE,
    FeedforwardCommand,
    FeedforwardFilter,
    InfoRequest,
    JointCommand,
    JointState,
    ResetRequest,
    RobotInfo,
    StopCommand,
    TrajectoryRequest,
    TrajectoryResponse,
    now,
)
from shared.motion import slow_path
from shared.periodic import LoopStats, run_periodic
from shared.robot_endpoint import (
    MAX_TRAJECTORY_TICKS,
    EndpointCore,
    StaleWatch,
    serve_endpoint,
)
from shared.safety import CommandFilter, CommandRejected
from shared.transport import Node, RequestRejected

log = logging.getLogger("flextrack.robot_emulator")

# Bounds of one request, so that no client holds the arm for long: MAX_TRAJECTORY_TICKS
# (10,000 rows, 100 s of motion; the studies send 2500) take ~2.3 s at the 4400 rows/s
# measured by the campaign. A trajectory still running after REQUEST_BUDGET_S stops
# there with a clear error (code "time_budget"), whatever its length: no request holds the arm
# longer (issue 12). At 2500 rows that needs >= 500 rows/s, 1/9 of the measured speed. Others
# are told "busy" after BUSY_WAIT_S.
__all__ = ["MAX_TRAJECTORY_TICKS", "EmulatorCore", "EmulatorService"]
REQUEST_BUDGET_S = 5.0
BUSY_WAIT_S = 0.1
# A stall of the emulator's process (a host that did not run it for 20 ms, as this 2-core VM
# does a few times a minute even for a SCHED_FIFO thread) must not stop the arm: Baxter's own
# joint servos keep running on their last setpoint while its client is silent. So the ticks
# the loop skipped are simulated with the setpoint held (no state is published for them:
# nobody read the robot then). Past 1 s the arm has long settled on the held setpoint.
MAX_HELD_TICKS = 100
# A reset while the wall-clock loop runs moves the arm there along a bounded-velocity path
# (shared/motion.py), one row per tick, as a real arm must, instead of teleporting it: peak
# joint speed RESET_SPEED_FRACTION of the velocity limit, faster (up to RESET_SPEED_MAX of
# it) for a move that would take longer than RESET_MAX_S; then the goal is held until the arm
# is within RESET_AT_REST of one tick's limit of it (at most RESET_SETTLE_TICKS), and the arm
# rests exactly there (the lockstep reset): that last step stays below one tick's limit too.
# Below half the limit: a measurement can be 20 ms old (sea_arm.py), so two
# published samples can be two ticks of motion apart, and those must stay within one tick's
# limit too (a full-range 3.4 rad move then takes 7.9 s, within a client's 10 s timeout).
RESET_SPEED_FRACTION = 0.3
RESET_SPEED_MAX = 0.45
RESET_MAX_S = 4.0
RESET_SETTLE_TICKS = 300
RESET_AT_REST = 0.5
LOOP_ALIVE_S = 1.0  # the wall-clock loop ticked this recently: the arm is live, resets move it
ESTOP = "e-stop (emulated: SIGUSR1; SIGUSR2 releases it)"  # the emulated e-stop's fault


@dataclass
class _ResetMove:
    """A real-time reset under way: rows left to play, then ticks to hold the goal."""

    rows: deque
    goal: np.ndarray
    settle: int = RESET_SETTLE_TICKS
    done: threading.Event = field(default_factory=threading.Event)
    failed: str = ""  # why the move ended early (a fault)


class EmulatorCore:
    """Request handlers and the real-time tick, with no Zenoh in them. Thread-safe."""

    def __init__(self, sim: SeaArm, instance: str = ""):
        self.sim = sim
        self.config: EmulatorConfig = sim.config
        self.arm = sim.arm
        c = self.config
        self.filter = CommandFilter(
            self.arm.lower, self.arm.upper, self.arm.velocity_limit, c.rate_hz,
            c.watchdog_timeout_s,
        )  # fmt: skip
        self.endpoint = EndpointCore(
            c.robot_id, "emulator", self.arm, c.rate_hz, c.lease_timeout_s, instance
        )
        self.lease = self.endpoint.lease
        self._fallback = False  # JointCommand.fallback of the current real-time target
        self.lock = threading.Lock()
        self._busy, self._busy_since = "", 0.0  # what holds the lock in lockstep, since when
        self.mode = "realtime"
        self._last_step = -np.inf  # monotonic time of the last lockstep step request, s
        self._seq = 0  # replies (info, reset, lockstep states)
        self.missed_ticks = 0  # real-time ticks the loop skipped (simulated with a held setpoint)
        self._stats_lock = threading.Lock()  # seq and jitter: never wait for a long trajectory
        self._parameters = sim.parameters()
        self._jitter_s: deque[float] = deque(maxlen=30_000)  # lateness of real-time ticks
        self.playout = FeedforwardPlayout(self.arm.dof, c.rate_hz)  # feedforward command mode
        self._ff_time = -np.inf  # monotonic arrival time of the last FeedforwardCommand, s
        self.loop_running = False  # EmulatorService's wall-clock loop drives realtime_tick
        self._loop_tick = -np.inf  # monotonic time of the last wall-clock tick, s
        self._move: _ResetMove | None = None  # a real-time reset under way
        # faults as a real arm has them (docs/protocol.md point 9), emulated on request (the
        # process's signals, __main__.py): an e-stop, and a sensor whose samples stop (the
        # endpoint sees it by the sample's own tick, StaleWatch, as the bridge by `ts`)
        self.estop = False  # requested: the next tick faults the endpoint and holds the arm
        self.sensor_frozen = False  # requested: q stops updating (the sample tick stops)
        self._estopped = False  # the e-stop as the tick applied it
        self._frozen: tuple[np.ndarray, np.ndarray, int] | None = None
        self._stale = StaleWatch()
        self._stale_fault = False  # the endpoint's fault is the stale sensor's
        self._fault_held = False  # the arm was made to hold for the current fault
        self._reset_locked(self.arm.home)

    # helpers -----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        with self._stats_lock:
            self._seq += 1
            return self._seq

    @contextlib.contextmanager
    def _held(self, timeout: float) -> Iterator[bool]:
        """The lock if it comes within `timeout` s (yields whether it did)."""
        got = self.lock.acquire(timeout=timeout)
        try:
            yield got
        finally:
            if got:
                self.lock.release()

    @contextlib.contextmanager
    def _locked(self, what: str) -> Iterator[None]:
        """The simulation lock for a lockstep request, or RequestRejected "busy" after
        BUSY_WAIT_S (saying what holds it) rather than a wait behind a long trajectory."""
        if not self.lock.acquire(timeout=BUSY_WAIT_S):
            held = time.monotonic() - self._busy_since
            raise RequestRejected(
                f"busy: {self._busy or 'another request'} has held the arm for {held:.1f} s "
                f"(limit {REQUEST_BUDGET_S:g} s); retry", code="busy",
            )  # fmt: skip
        self._busy, self._busy_since = what, time.monotonic()
        try:
            yield
        finally:
            self._busy = ""
            self.lock.release()

    def _reset_locked(self, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, qd = self.sim.reset(q0)
        self.filter.reset(q0)
        self.playout.reset()
        self._q = q  # the freshest measurement: what the feedforward law feeds back
        return q, qd

    def _state(
        self, q: np.ndarray, qd: np.ndarray, applied, flags: int, cseq: int, seq: int | None = None
    ) -> JointState:
        return JointState(
            seq=self._next_seq() if seq is None else seq, stamp=now(), tick=self.sim.tick_count,
            position=q, velocity=qd, applied=np.asarray(applied, dtype=float), flags=int(flags),
            command_seq=int(cseq),
        )  # fmt: skip

    def commander_token(self, client: str, present: bool) -> None:
        """A commander's liveliness token came or went (ServiceWatcher callback)."""
        self.endpoint.commander_token(client, present)

    # handlers ----------------------------------------------------------------------------
    def info(self, _req: InfoRequest) -> RobotInfo:
        params = dict(self._parameters)
        params["mode"] = self.mode
        params.update(self.jitter_stats())
        params["realtime_missed_ticks"] = self.missed_ticks
        params.update(self.playout.stats.as_dict())
        params["watchdog_timeout_s"] = self.config.watchdog_timeout_s
        return self.endpoint.info(params, self._next_seq())

    # the endpoint contract (shared/robot_endpoint.py): lease, pose policy, faults there
    def reset(self, req: ResetRequest) -> JointState:
        return self.endpoint.reset(req, self)

    def step(self, cmd: JointCommand) -> JointState:
        return self.endpoint.step(cmd, self)

    def trajectory(self, req: TrajectoryRequest) -> TrajectoryResponse:
        return self.endpoint.trajectory(req, self)

    def command(self, cmd: JointCommand, _key: str = "") -> None:
        self.endpoint.command(cmd, self)

    def feedforward(self, cmd: FeedforwardCommand, _key: str = "") -> None:
        self.endpoint.feedforward(cmd, self)

    # motions (the Backend of shared.robot_endpoint) ---------------------------------------
    def play_reset(self, q0: np.ndarray) -> JointState:
        """Rest at q0 (a checked pose): the one place a reset motion is played. While the
        wall-clock loop drives the arm in real time, it first moves there along
        shared.motion.slow_path, one row per published tick (never in one sample)."""
        with self._locked("a reset"):
            live = self.loop_running and time.monotonic() - self._loop_tick < LOOP_ALIVE_S
            if self.mode != "realtime" or not live:
                self.mode = "lockstep"  # the arm waits at rest until the next command
                q, qd = self._reset_locked(q0)
                return self._state(q, qd, q0, 0, -1)
            move = self._start_move(q0)
        return self._wait_move(move)

    def _start_move(self, q0: np.ndarray) -> _ResetMove:
        """A real-time reset: the path from the setpoint to q0 (under the lock)."""
        v = self.arm.velocity_limit
        start = self.filter.applied.copy()
        need = np.abs(q0 - start) * np.pi / 2 / RESET_MAX_S  # peak speed for RESET_MAX_S
        speed = np.clip(need, RESET_SPEED_FRACTION * v, RESET_SPEED_MAX * v)
        self.playout.reset()
        self._move = _ResetMove(deque(slow_path(start, q0, speed, self.config.rate_hz)), q0)
        return self._move

    def _wait_move(self, move: _ResetMove) -> JointState:
        ticks = len(move.rows) + move.settle
        if not move.done.wait(2.0 * ticks / self.config.rate_hz + 2.0):
            with self.lock:
                if self._move is move:
                    self._move = None  # the arm holds where the move had brought it
            raise RequestRejected(f"reset: the {ticks}-tick move did not finish; retry")
        if move.failed:
            raise RequestRejected(move.failed, code="fault")
        with self._locked("a reset"):  # at rest there: the lockstep contract from here on
            self.mode = "lockstep"
            q, qd = self._reset_locked(move.goal)
            return self._state(q, qd, move.goal, 0, -1)

    def _move_tick(self, now_s: float) -> bool:
        """Submit this tick's row of a real-time reset (under the lock); True on its last."""
        move = self._move
        assert move is not None
        row = move.rows.popleft() if move.rows else move.goal
        if not move.rows:
            move.settle -= 1
        self.filter.submit(row, None, now=now_s)
        off = np.abs(self._q - move.goal) / self.filter.max_step  # in ticks of the limit
        return move.settle <= 0 or (not move.rows and float(np.max(off)) < RESET_AT_REST)

    def play_step(self, cmd: JointCommand) -> JointState:
        """Lockstep: apply one command, advance one tick, return the measurement.

        Steps arriving less than the watchdog timeout apart form one session whose seq
        must increase; after a longer pause (or a reset) a new client may start from any
        seq, as after a real-time watchdog hold.
        """
        wall = time.monotonic()
        with self._locked("a step"):
            if self.mode != "lockstep" or wall - self._last_step > self.config.watchdog_timeout_s:
                self.filter.restart_sequence()
            self._last_step = wall
            self.mode = "lockstep"
            self.playout.reset()
            try:
                self.filter.submit(cmd.position, cmd.seq)
            except CommandRejected as exc:
                raise RequestRejected(str(exc)) from exc
            applied = self.filter.step()
            q, qd = self.sim.tick(applied.position)
            self._q = q
            return self._state(q, qd, applied.position, applied.flags, applied.command_seq)

    def play_trajectory(
        self, req: TrajectoryRequest, start: np.ndarray | None
    ) -> TrajectoryResponse:
        """Lockstep: play req.command row by row through the safety filter (from rest at
        `start`, a checked pose, unless None)."""
        n = len(req.command)
        with self._locked(f"a {n}-row trajectory"):
            self.mode = "lockstep"
            self.playout.reset()
            t0 = time.perf_counter()
            if start is not None:
                self._reset_locked(start)
            Q, QD, A = (np.empty((n, self.arm.dof)) for _ in range(3))
            flags = np.zeros(n, dtype=np.int64)
            budget = REQUEST_BUDGET_S
            for i in range(n):
                if i % 50 == 0 and i and self.endpoint.fault:
                    self._q = Q[i - 1]
                    raise RequestRejected(
                        f"motion stopped: robot faulted: {self.endpoint.fault}", code="fault"
                    )
                if i % 50 == 0 and i and time.perf_counter() - t0 > budget:
                    self._q = Q[i - 1]
                    raise RequestRejected(
                        f"time budget: {i} of {n} rows played in {time.perf_counter() - t0:.1f}"
                        f" s (budget {budget:g} s); the arm stopped there. The host is "
                        "overloaded, or send shorter trajectories", code="time_budget",
                    )  # fmt: skip
                self.filter.submit(req.command[i])
                applied = self.filter.step()
                A[i], flags[i] = applied.position, applied.flags
                Q[i], QD[i] = self.sim.tick(applied.position)
            self._q = Q[-1]
            seconds = time.perf_counter() - t0
        return TrajectoryResponse(
            seq=self._next_seq(), stamp=now(), position=Q, velocity=QD, applied=A, flags=flags,
            sim_seconds=seconds,
        )  # fmt: skip

    def take_command(self, cmd: JointCommand) -> None:
        """Real-time command (subscriber, lease checked): becomes the target of the next
        ticks. Dropped while a lockstep request holds the arm (it would restart real-time
        motion after it)."""
        with self._held(BUSY_WAIT_S) as got:
            if not got:
                log.warning("dropped real-time command seq %s: busy with %s", cmd.seq, self._busy)
                return
            if self._move is not None:
                return  # a real-time reset is moving the arm
            try:
                accepted = self.filter.submit(cmd.position, cmd.seq, now=time.monotonic())
            except CommandRejected as exc:
                log.warning("dropped real-time command seq %s: %s", cmd.seq, exc)
                return
            if accepted:
                self._fallback = bool(cmd.fallback)
            if self.mode != "realtime":
                log.info("real-time command received: mode lockstep -> realtime")
                self.mode = "realtime"
            if self.playout.active:
                log.info("position command: feedforward stream ended")
                self.playout.reset()
            if not accepted:
                log.debug("dropped stale command seq %s (last %s)", cmd.seq, self.filter.last_seq)

    def take_feedforward(self, cmd: FeedforwardCommand) -> None:
        """Feedforward mode (subscriber, lease checked): buffer q_d(n) / q_f(n) for the tick
        that plays n."""
        with self._held(BUSY_WAIT_S) as got:
            if not got:
                log.warning("dropped feedforward index %s: busy with %s", cmd.index, self._busy)
                return
            if self._move is not None:
                return  # a real-time reset is moving the arm
            silent = time.monotonic() - self._ff_time > self.config.watchdog_timeout_s
            if silent and self.playout.active and cmd.index < self.playout.next_index:
                self.playout.reset()  # after a watchdog hold, an older index is a new stream
            try:
                self.playout.submit(cmd)
            except FeedforwardRejected as exc:
                log.warning("dropped feedforward command index %s: %s", cmd.index, exc)
                return
            self._ff_time = time.monotonic()
            self._fallback = False  # the playout flags its own late samples
            if self.mode != "realtime":
                log.info("feedforward command received: mode lockstep -> realtime")
                self.mode = "realtime"

    def feedforward_filter(self, msg: FeedforwardFilter) -> RobotInfo:
        return self.endpoint.feedforward_filter(msg, self)

    def take_feedforward_filter(self, msg: FeedforwardFilter) -> RobotInfo:
        """Feedforward mode (queryable, lease checked): the linear filter played when the
        learned q_f is late."""
        try:
            linear = LinearFilter.from_message(msg, self.arm.dof)
        except FeedforwardRejected as exc:
            raise RequestRejected(f"feedforward filter: {exc}") from exc
        with self._locked("a feedforward filter"):
            self.playout.set_filter(linear)
        log.info("feedforward filter %s", "cleared" if linear is None else linear.model or "set")
        return self.info(InfoRequest())

    def stop(self, msg: StopCommand, _key: str = "") -> None:
        self.endpoint.stop(msg, self)

    def take_stop(self, msg: StopCommand) -> None:
        """StopCommand (subscriber, no lease): a feedforward stream holds the arm at its next
        tick, or resumes on its reference (shared/feedforward_mode.py); anything else ignores
        it."""
        with self._held(BUSY_WAIT_S) as got:
            if got and self.mode == "realtime":
                self.playout.stop(msg.source) if msg.hold else self.playout.resume(msg.source)

    def _feedforward_tick(self, now_s: float) -> TickCommand | None:
        """Submit this tick's q_c of a feedforward stream to the filter (under the lock)."""
        if not self.playout.active:
            return None
        if now_s - self._ff_time > self.config.watchdog_timeout_s:
            # the filter's watchdog holds, as for position commands; the stream keeps its
            # clock, so a client back after a stall resumes at the index due now
            return None
        tick = self.playout.next_command(self._q, now_s)
        target = self.filter.applied if tick.target is None else tick.target  # None: hold
        # stamped with the stream's last arrival, so the watchdog sees a silent client
        self.filter.submit(target, None, now=self._ff_time)
        return tick

    def realtime_tick(self, lateness_s: float = 0.0, missed_ticks: int = 0) -> JointState | None:
        """One wall-clock tick, after simulating the `missed_ticks` before it that the loop
        skipped (setpoint held, see MAX_HELD_TICKS); None (nothing done) in lockstep mode.
        Published states count up by one (`seq`) and carry the robot's tick, so a
        subscriber tells a state lost on the way (seq gap) from a missed tick (tick gap)."""
        self._emulated_estop()  # also in lockstep: a trajectory checks the fault as it plays
        with self._held(1.0 / self.config.rate_hz) as got:
            if not got or self.mode != "realtime":  # not got: a lockstep request holds the arm
                return None
            self.missed_ticks += missed_ticks
            for _ in range(min(missed_ticks, MAX_HELD_TICKS)):
                self._q, _qd = self.sim.tick(self.filter.applied)
            now_s = self._loop_tick = time.monotonic()
            self._hold_if_faulted()
            moved = self._move_tick(now_s) if self._move is not None else None
            ff = self._feedforward_tick(now_s) if moved is None else None
            applied = self.filter.step(now=now_s)
            q, qd, fresh = self._sensor(*self.sim.tick(applied.position), now_s)
            self._q = q
            with self._stats_lock:
                self._jitter_s.append(lateness_s)
            flags, cseq = applied.flags | (0 if fresh else FLAG_STALE_STATE), applied.command_seq
            if self._fallback:
                flags |= FLAG_FEEDFORWARD_LATE
            if ff is not None:
                flags, cseq = flags | ff.flags, ff.index
            if moved:
                self._move, move = None, self._move
                move.done.set()
            return self.endpoint.published(self._state(q, qd, applied.position, flags, cseq, 0))

    # emulated faults ------------------------------------------------------------------------
    def _emulated_estop(self) -> None:
        """Apply a requested e-stop (or its release): the endpoint refuses every command."""
        if self.estop == self._estopped:
            return
        self._estopped = self.estop
        if self.estop:
            self.endpoint.set_fault(ESTOP)
            self._stale_fault = False
        elif self.endpoint.fault == ESTOP:
            self.endpoint.clear_fault()

    def _hold_if_faulted(self) -> None:
        """Faulted: once, the arm holds its setpoint now (a reset move ends with the reason,
        a stream or a feedforward playout is dropped). Under the lock."""
        if not self.endpoint.fault:
            self._fault_held = False
            return
        if self._fault_held:
            return
        self._fault_held = True
        self.filter.reset(self.filter.applied)
        self.playout.reset()
        if self._move is not None:
            self._move, move = None, self._move
            move.failed = f"reset stopped: robot faulted: {self.endpoint.fault}"
            move.done.set()

    def _sensor(
        self, q: np.ndarray, qd: np.ndarray, now_s: float
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """What the arm's sensor reports this tick, and whether it is a new sample: a frozen
        sensor repeats its last one, and past STALE_STATE_S the endpoint faults until the
        samples move again (judged by the sample's own tick, shared StaleWatch)."""
        if self.sensor_frozen and self._frozen is None:
            self._frozen = (q, qd, self.sim.tick_count)
        elif not self.sensor_frozen:
            self._frozen = None
        q, qd, tick = self._frozen or (q, qd, self.sim.tick_count)
        fresh, stale = self._stale.observe(float(tick), now_s)
        if stale and not self.endpoint.fault:
            self.endpoint.set_fault(stale)
            self._stale_fault = True
        elif fresh and self._stale_fault:
            self.endpoint.clear_fault()
            self._stale_fault = False
        return q, qd, fresh

    def jitter_stats(self) -> dict:
        """Lateness of real-time ticks against their drift-free schedule, ms."""
        with self._stats_lock:
            lateness = np.array(self._jitter_s)
        if len(lateness) == 0:
            return {"realtime_ticks": 0}
        return {
            "realtime_ticks": len(lateness),
            "tick_jitter_p50_ms": float(np.percentile(lateness, 50) * 1e3),
            "tick_jitter_p99_ms": float(np.percentile(lateness, 99) * 1e3),
            "tick_jitter_max_ms": float(lateness.max() * 1e3),
        }


class EmulatorService:
    """EmulatorCore on Zenoh: declares every endpoint, runs the 100 Hz loop, announces."""

    def __init__(self, core: EmulatorCore, node: Node):
        self.core, self.node = core, node
        core.endpoint.instance = core.endpoint.instance or node.instance  # who answers info
        self._state_pub = serve_endpoint(node, core.endpoint, core, core.info)
        self._stop = threading.Event()
        core.loop_running = True  # resets in real time now move the arm (EmulatorCore.reset)
        self._loop = threading.Thread(target=self._run_loop, name="realtime-100Hz", daemon=True)
        self._loop.start()
        node.announce()  # only now is every endpoint declared

    def _run_loop(self) -> None:
        """Drift-free schedule (shared.periodic): a loop more than one period late (or held
        by a lockstep request) skips the lost ticks instead of bursting to catch up (a
        missed tick is gone, as on a real robot); the arm keeps moving through it under the
        held setpoint (EmulatorCore.realtime_tick)."""
        stats = LoopStats()
        skipped_seen = 0

        def work(_k: int, _now: float) -> None:
            nonlocal skipped_seen
            missed, skipped_seen = stats.skipped - skipped_seen, stats.skipped
            state = self.core.realtime_tick(stats.late_s, missed)
            if state is not None:
                self._state_pub.put(encode(state))

        run_periodic(
            work,
            1.0 / self.core.config.rate_hz,
            self._stop.is_set,
            max_catch_up=1,
            record_work=False,
            stats=stats,
            name="emulator tick",
        )

    def close(self) -> None:
        self._stop.set()
        self._loop.join(timeout=2.0)
