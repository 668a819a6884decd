"""The teleop study's compensated run: a person (or a script) drives, this relays and records.

    twists (script or device) -> teleop QP -> q_d at 100 Hz -> inference stream (BRNN)
        -> q_f(t - T/2 + 1) -> robot, feedforward mode: the law at its own tick -> q

The coordinator plays the input device when a script is given (clients/teleop.py
play_twists) and relays, with no polling anywhere (clients/teleop_relay.py: each sample wakes
the thread blocked on its channel): q_d(t) to the inference stream and to the robot, q_f(n)
to the robot the moment it arrives. The robot buffers by index and applies
q_c(n) = q_f(n) - k (q - q_d(n - 1)) L + D ticks after q_d(n) reached it (L = T/2 - 1 the
BRNN's lookahead, D = the jitter buffer's slack), with its freshest q; a q_f that misses its
tick is a baseline tick, flagged in JointState. An endpoint without the feedforward mode
gets position commands from `CompensatedTracker` run here, on the same delayed reference.

Live (no script): the recording never dies with its input: the teleop service going away
(no q_d for 1 s and its liveliness token gone, or no q_d for 10 s: a starved host stalls a
live teleop for a second) or its input going away (runs/teleop_gate.py LiveGate) ends the
run cleanly with what was recorded, and so does Ctrl-C. A robot commanded by another client
ends the run in one line (`CommandRefused`); a robot that faults ends it too, with the
robot's reason (`RealtimeRun.fault`), keeping every tick recorded up to it.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable

import numpy as np

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop import play_twists, robot_mode, teleop_announced
from services.coordinator.clients.teleop_relay import RobotStates, TeleopRelay
from services.coordinator.runs.teleop_gate import (
    DEFAULT_SLACK,
    INPUT_GONE_TICKS,
    QD_GONE_S,
    QD_TIMEOUT_S,
    LiveGate,
    check_commander,
)
from services.coordinator.science.methods import compensated_method
from services.coordinator.science.realtime import FAULTED, CompensatedTracker, RealtimeRun
from services.coordinator.science.teleop import feedforward_levels, record_from_states
from shared.errors import FlextrackError
from shared.messages import (
    FLAG_STOPPED,
    DesiredSetpoint,
    FeedforwardFilter,
    FeedforwardSample,
    StreamSample,
    now,
)
from shared.realtime import drop_realtime_priority, settle_heap, try_realtime_priority
from shared.robot import RobotFaulted, state_losses
from shared.robot_endpoint import RATE_HZ
from shared.teleop_script import TwistScript
from shared.transport import NoReply, RemoteError


class TeleopSilent(FlextrackError, RuntimeError):
    """A scripted run got no q_d from the teleop service."""


def give_robot_linear_filter(env: Live, log: Callable[[str], None]) -> bool:
    """Hand the robot the inference service's linear FIR as its fallback for late learned
    q_f (cleared when there is none, so an old one is never used). True if it has one."""
    try:
        spec = env.inference.linear_filter()
    except (RemoteError, NoReply) as exc:
        log(f"teleop: no linear FIR for the robot to fall back to ({exc}); late q_f -> q_d")
        spec = FeedforwardFilter(seq=0, stamp=now())
    try:
        env.robot.set_feedforward_filter(spec)
    except (RemoteError, NoReply) as exc:
        log(f"teleop: the robot takes no linear fallback filter ({exc}); late q_f -> q_d")
        return False
    return spec.taps is not None


class CompensatedRun:
    """One live run: every handler runs in the relay's drain thread of its sample.

    q_d(t) from the teleop -> the inference stream, and (robot mode) straight on to the robot
    as FeedforwardCommand(t, q_d) so the robot can always fall back to the baseline;
    q_f(n) from the inference -> FeedforwardCommand(n, q_d, q_f) to the robot at once. The
    robot plays index n L + D ticks after q_d(n) reached it. Coordinator mode (an endpoint
    without "feedforward"): the law runs here when q_d(t) arrives, for index t - L - D.
    """

    def __init__(
        self,
        env: Live,
        gain: float,
        lookahead: int,
        slack: int,
        use_feedforward: bool,
        robot: bool,
        rt_priority: int | None = None,
        gate: LiveGate | None = None,
        model: str = "inverse",
    ):
        self.env, self.gain, self.use_feedforward, self.robot = env, gain, use_feedforward, robot
        self.gate = gate or LiveGate(live=False)  # one q_d source; the live input going away
        self.input_gone = False
        self.client = env.robot.commander_id()  # the lease: our FeedforwardCommands name us
        self.delay, self.lookahead, self.model = lookahead + slack, lookahead, model
        self.joints = len(env.robot.info().joint_names)
        self.lock = threading.Lock()
        self.closed = False
        self.tick = threading.Event()  # set on every q_d: the main thread checks the end
        # Index n = the teleop's tick number (its seq) minus the first one: the reference
        # keeps the teleop's clock, so ticks the teleop skipped after a stall (or samples
        # lost on the way) are gaps, not a shift of every later index against the robot's.
        self.first_seq: int | None = None
        self.desired: dict[int, np.ndarray] = {}
        self.order: list[int] = []  # indices in arrival order
        self.desired_at: dict[int, float] = {}  # arrival, time.time() s
        self.desired_stamp: dict[int, float] = {}  # the teleop's publication stamp
        self.row: dict[int, int] = {}  # coordinator mode: index -> the tracker's sample
        self.feedforward: dict[int, np.ndarray] = {}
        self.feedforward_at: dict[int, float] = {}
        self.sent_at: dict[int, float] = {}  # full FeedforwardCommand sent to the robot
        self.latencies: list[float] = []
        self.tracker = CompensatedTracker(gain, self.delay, use_feedforward)
        session, rid = env.node.session, env.robot.robot
        self.states = RobotStates(session, rid, self.joints, rt_priority)
        self.relay = TeleopRelay(session, rid, self.joints, uuid.uuid4().hex[:8],
                                 self._on_desired, self._on_feedforward, rt_priority)  # fmt: skip

    def _send_robot(self, n: int, q_d: np.ndarray, q_f: np.ndarray | None) -> None:
        # source: the teleop's stops hold this stream, never a replay's
        self.env.robot.send_feedforward(n, q_d, q_f, self.gain, self.delay, source=self.gate.source)

    def _take(self, msg: DesiredSetpoint, arrival: float) -> int | None:
        """Record q_d(t) (under the lock); its index t, or None when it is not the run's."""
        if self.closed or not self.gate.accept(msg):
            return None
        if self.gate.input_gone(msg):
            self.input_gone = True
            self.tick.set()
            return None
        if self.first_seq is None:
            self.first_seq = msg.seq
        t = msg.seq - self.first_seq
        if t in self.desired or t < 0:
            return None  # a repeated or older q_d: the teleop restarted its count
        self.desired[t] = msg.position
        self.order.append(t)
        self.desired_at[t] = arrival
        self.desired_stamp[t] = msg.stamp
        return t

    def _on_desired(self, msg: DesiredSetpoint) -> None:
        arrival = time.time()
        with self.lock:
            t = self._take(msg, arrival)
        if t is None:
            return
        self.relay.stream(StreamSample(seq=t, stamp=now(), position=msg.position, reset=t == 0,
                                       model=self.model))  # fmt: skip
        if self.robot:
            # without compensation q_f = q_d: the robot runs the baseline law, never "late"
            self._send_robot(t, msg.position, None if self.use_feedforward else msg.position)
        else:
            with self.lock:
                self.row[t] = self.tracker.add_desired(msg.position)
                measured = self.states.position
                q_c = self.tracker.command(msg.position if measured is None else measured)
                fell_back = bool(self.tracker.record.fallback and self.tracker.record.fallback[-1])
            self.env.robot.send_command(
                self.tracker.desired[0] if q_c is None else q_c, fallback=fell_back
            )
        self.tick.set()

    def _on_feedforward(self, ff: FeedforwardSample) -> None:
        arrival = time.time()
        with self.lock:
            n = ff.index
            self.feedforward[n] = ff.feedforward
            self.feedforward_at[n] = arrival
            self.latencies.append(ff.latency_s * 1e3)
            q_d = self.desired.get(n)
            if not self.robot and n in self.row:
                self.tracker.add_feedforward(self.row[n], ff.feedforward)
        if self.robot and self.use_feedforward and q_d is not None:
            self._send_robot(n, q_d, ff.feedforward)
            self.sent_at[n] = time.time()

    def finish(self) -> None:
        """Stop taking q_d, flush the stream, let the robot play out its buffer."""
        with self.lock:
            self.closed = True
            last = max(self.order, default=None)
        if last is not None:
            self.relay.stream(StreamSample(seq=last + 1, stamp=now(),
                                           position=self.desired[last], end=True))  # fmt: skip
        time.sleep((self.delay + 3) / RATE_HZ if self.robot else 1.0 / RATE_HZ)

    def close(self) -> None:
        self.relay.close()
        self.states.close()

    def _lost(self, states_lost: int) -> dict:
        return {
            "desired": (max(self.order) + 1 - len(self.order)) if self.order else 0,
            "feedforward": sum(n not in self.feedforward for n in self.order)
            if self.use_feedforward
            else 0,
            "robot_states": states_lost if self.robot else 0,
        }

    def result(self) -> RealtimeRun:
        if self.robot:
            record, applied = record_from_states(
                self.states.log, self.desired, self.feedforward, self.use_feedforward
            )
        else:
            last = self.desired[self.order[-1]] if self.order else None
            self.tracker.finish(self.states.position if self.states.position is not None else last)
            record, applied = self.tracker.record, {}
        states_lost, missed, missed_at = state_losses(self.states.log)
        timing = {
            "desired_at": self.desired_at,
            "desired_stamp": self.desired_stamp,
            "feedforward_at": self.feedforward_at,
            "sent_at": self.sent_at,
            "applied_stamp": {n: s.stamp for n, s in applied.items()},
            "robot_missed_at": missed_at,
        }
        # held ticks: the pose held is the reference both runs are measured against
        held = {n: st.applied for n, st in applied.items() if st.flags & FLAG_STOPPED}
        stream = np.array([held.get(n, self.desired[n]) for n in self.order])
        return RealtimeRun(
            record, stream, np.array(self.latencies),
            mode="robot" if self.robot else "coordinator", delay_ticks=self.delay,
            timing=timing, lost=self._lost(states_lost),
            robot_missed_ticks=missed if self.robot else 0, source=self.gate.source,
            stream_index=np.array(self.order, dtype=np.int64),
            levels=feedforward_levels(applied) if self.robot else {},
        )  # fmt: skip


def run_compensated(
    env: Live,
    script: TwistScript | None,
    gain: float,
    lookahead: int,
    tail_s: float = 1.0,
    log: Callable[[str], None] = print,
    duration_s: float | None = None,
    use_feedforward: bool = True,
    slack: int = DEFAULT_SLACK,
    twists: list[float] | None = None,
    rt_priority: int | None = None,
) -> RealtimeRun:
    """Live teleop with real-time BRNN compensation. With a script the coordinator plays the
    input device and stops `tail_s` after it ends; without one, a person drives the teleop
    service (gamepad, keyboard) and the run lasts `duration_s` or until Ctrl-C. The
    reference is delayed by lookahead + `slack` ticks; a stall shorter than `slack` ticks
    costs no fallback. `twists` (if given) receives each twist's publication time; the relay
    threads run at SCHED_FIFO `rt_priority` where the OS allows it (None: normal)."""
    if rt_priority:  # this thread too: it shares the GIL with the relay threads
        try_realtime_priority(rt_priority)
    settle_heap()  # no startup-sized garbage collection inside the 100 Hz relay
    gate = LiveGate(live=script is None, log=log)
    robot = robot_mode(env)
    if robot and use_feedforward:
        give_robot_linear_filter(env, log)
    model = compensated_method().realtime.model  # the model the method streams (registry)
    run = CompensatedRun(env, gain, lookahead, slack, use_feedforward, robot, rt_priority, gate,
                         model)  # fmt: skip
    stop, fault = threading.Event(), ""
    player = _start_player(env, script, stop, twists, rt_priority)
    try:
        ended = _relay_until_end(run, env, player, script is not None, duration_s, tail_s, log)
        run.finish()
    except KeyboardInterrupt:
        ended = "Ctrl-C"
        log("teleop: stopped by Ctrl-C; keeping what was recorded")
    except RobotFaulted as exc:  # the robot holds the arm: end here, keep what was recorded
        ended, fault = FAULTED, str(exc)
        log(f"teleop: {exc}; ending the run with what was recorded")
    finally:
        stop.set()
        if player is not None:
            player.join(timeout=2.0)
        run.close()
        drop_realtime_priority()
    result = run.result()
    result.ended, result.fault = ended, fault
    if script is None and ended not in ("duration", "Ctrl-C", FAULTED):
        ticks = len(result.record.command)
        log(f"teleop: {ended}; ending the run with the {ticks} ticks recorded")
    return result


def _start_player(
    env: Live,
    script: TwistScript | None,
    stop: threading.Event,
    twists: list[float] | None,
    rt_priority: int | None,
) -> threading.Thread | None:
    """The coordinator as the input device: a thread publishing the script's twists."""
    if script is None:
        return None
    published = twists if twists is not None else []
    player = threading.Thread(
        target=play_twists,
        args=(env.node.session, env.robot.robot, script, stop, published, rt_priority),
        daemon=True,
    )
    player.start()
    return player


def _silence(run: CompensatedRun, scripted: bool, silent: float) -> str:
    """Why a run with no q_d for `silent` s (the teleop service not announced) is over."""
    if scripted:
        raise TeleopSilent(f"no q_d from the teleop service for {silent:g} s")
    if run.order:
        return f"the teleop service stopped sending q_d ({silent:g} s without any)"
    return f"no q_d from a teleop service for {silent:g} s"


def _relay_until_end(
    run: CompensatedRun,
    env: Live,
    player: threading.Thread | None,
    scripted: bool,
    duration_s: float | None,
    tail_s: float,
    log: Callable[[str], None],
) -> str:
    """Wake on every q_d (the drain threads relay it) until the run is over; returns why:
    the script played out plus its tail, the duration, the input or the teleop gone."""
    t_end = None if duration_s is None else time.monotonic() + duration_s
    end_at = None
    silent = 0.0  # s without q_d
    while True:
        if not run.tick.wait(QD_TIMEOUT_S):  # the teleop's 100 Hz q_d drives everything
            silent += QD_TIMEOUT_S
            if silent < QD_GONE_S and teleop_announced(env, run.gate.source):
                if silent == QD_TIMEOUT_S:
                    log(
                        f"teleop: no q_d for {QD_TIMEOUT_S:g} s, but the teleop service is still "
                        f"announced (a stalled host?): waiting up to {QD_GONE_S:g} s"
                    )
                if t_end is not None and time.monotonic() >= t_end:
                    return "duration"
                continue
            return _silence(run, scripted, silent)
        run.tick.clear()
        silent = 0.0
        if run.input_gone:
            return f"the teleop input stopped (no twists for {INPUT_GONE_TICKS} ticks)"
        t = max(run.order, default=0)  # the teleop's tick: skipped ticks still count
        check_commander(run.states.commander, env.robot, len(run.order), run.states.fault)
        if t_end is not None and time.monotonic() >= t_end:
            return "duration"
        if end_at is None and player is not None and not player.is_alive():
            end_at = t + run.delay + int(tail_s * RATE_HZ)
            log(f"teleop script finished at sample {t}; recording {end_at - t} more ticks")
        if end_at is not None and t >= end_at:
            return "script"
