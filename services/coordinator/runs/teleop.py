"""The teleoperation study in real time (paper Section V-D), over live services.

    twists (script or device) -> teleop QP -> q_d at 100 Hz -> inference stream (BRNN)
        -> q_f(t - T/2 + 1) -> robot, feedforward mode: the law at its own tick -> q

The coordinator plays the input device (it publishes the script's twists on
keys.teleop_twist at 100 Hz) and relays, with no polling anywhere (each sample wakes the
thread blocked on its channel): q_d(t) to the inference stream and to the robot, q_f(n) to
the robot the moment it arrives. The robot buffers by index and applies
q_c(n) = q_f(n) - k (q - q_d(n - 1)) L + D ticks after q_d(n) reached it (L = T/2 - 1 the
BRNN's lookahead, D = the jitter buffer's slack), with its freshest q; a q_f that misses its
tick is a baseline tick, flagged in JointState. An endpoint without the feedforward mode
gets position commands from `CompensatedTracker` run here, on the same delayed reference.
The baseline run replays the very same q_d at 100 Hz with q_f = q_d on the same delayed
reference, so both runs are measured against one reference; after a stall it sends the
samples it owes at once (the robot buffers them by index), so the robot never waits for
samples that are already overdue.

Live (no script): a person drives the teleop service. The recording never dies with its
input: the teleop service going away (no q_d for 1 s and its liveliness token gone, or no
q_d for 10 s: a starved host stalls a live teleop for a second) or its input going away
(input lost for INPUT_GONE_TICKS after it had been driving) ends the run cleanly with what
was recorded, and so does Ctrl-C. q_d comes from one teleop service (`DesiredSetpoint.source`;
another one's setpoints are ignored). Every command names this client for the robot's
command lease; a robot commanded by another client ends the run in one line
(`CommandRefused`). A robot that faults (its states flag FLAG_FAULT, or it refuses with code
"fault") ends a run too, with the robot's reason in one line (`RealtimeRun.fault`), keeping
every tick recorded up to it; the scripted study then saves what it has as teleop_partial.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from services.coordinator.clients.live import Live
from services.coordinator.clients.robot import CommandRefused
from services.coordinator.runs.host_stalls import HostStallProbe, attribute_to_host
from services.coordinator.runs.slack import resolve_slack
from services.coordinator.science.control import TrackResult
from services.coordinator.science.experiments import (
    MethodRun,
    StudyInterrupted,
    StudyResult,
    interrupted,
)
from services.coordinator.science.metrics import noise_floor, tracking_error
from services.coordinator.science.realtime import CompensatedTracker, RealtimeRecord
from services.coordinator.science.studies import STUDIES
from shared import keys
from shared.codec import DecodeError, decode, encode
from shared.errors import FlextrackError
from shared.messages import (
    FLAG_FAULT,
    FLAG_FEEDFORWARD_LATE,
    FLAG_FEEDFORWARD_LINEAR,
    FLAG_STOPPED,
    DesiredSetpoint,
    FeedforwardFilter,
    FeedforwardSample,
    InfoRequest,
    JointState,
    ModelInfo,
    ResetRequest,
    StreamSample,
    TeleopInfo,
    Twist,
    now,
)
from shared.periodic import run_periodic
from shared.realtime import drop_realtime_priority, settle_heap, try_realtime_priority
from shared.robot import RobotFaulted, state_losses
from shared.robot_description import load_arm
from shared.teleop_script import TwistScript, load_script
from shared.transport import NoReply, RemoteError, discover, request

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_SCRIPT = REPO_ROOT / "services" / "teleop" / "sessions" / "random_user.json"
RATE_HZ = 100.0
# Jitter buffer: ticks of reference delay beyond the BRNN's lookahead, so a stall of the
# inference stream shorter than this costs no fallback. Chosen by measurement: see
# `flextrack bench realtime` (fallback_share_by_slack) and docs/protocol.md: the smallest D
# with no fallback in the first four 60 s phases measured on 2026-12-15 (3 still let 1-3
# ticks a minute fall back). 18 later phases needed D = 1-4 outside the VM's 45-130 ms host
# freezes; no D short of ~14 absorbs those, so D stayed 5.
DEFAULT_SLACK = 5
# SCHED_FIFO the bench asks for (shared/realtime.py; `flextrack --rt-priority` elsewhere): on a
# loaded host the relay otherwise waits for a core (measured, issue 11: q_d up to 216 ms late)
RT_PRIORITY = 20
QD_TIMEOUT_S = 1.0  # no q_d for this long: the teleop service is gone, unless still announced
QD_GONE_S = 10.0  # ... then this long (a starved host stalls a live teleop for seconds:
# measured 1 s gaps at load 14 on 2 cores, which ended live runs that were still driving)
INPUT_GONE_TICKS = 100  # live: this many q_d ticks in a row with the input lost, after
# driving, mean the person's input is gone (ticks, not wall time: a stalled host pauses both)
REFUSED_TICKS = 50  # ticks the robot may name another commander before we give up
FAULTED = "robot faulted"  # RealtimeRun.ended of a run the robot's fault ended (`fault`: why)
log = logging.getLogger("flextrack.coordinator")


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


@dataclass
class LiveGate:
    """Which q_d a run records and when a live run is over; pure.

    The first source seen is the run's q_d source; setpoints from any other source are
    ignored (reported once each). Live runs end when the input is gone: INPUT_GONE_TICKS
    setpoints in a row with status `input_lost` after the teleop had real input."""

    live: bool
    log: Callable[[str], None] = print
    source: str = ""
    ignored: set[str] = field(default_factory=set)
    driven: bool = False  # the teleop has had input in this run
    lost_ticks: int = 0  # setpoints in a row with the input lost

    def accept(self, msg: DesiredSetpoint) -> bool:
        if not self.source:
            self.source = msg.source or "?"
            self.log(f"teleop: q_d from teleop service {self.source}")
        if (msg.source or "?") == self.source:
            return True
        if msg.source not in self.ignored:
            self.ignored.add(msg.source)
            self.log(f"teleop: ignoring q_d from a second source {msg.source!r}")
        return False

    def input_gone(self, msg: DesiredSetpoint) -> bool:
        if not self.live:
            return False
        if msg.status != "input_lost":
            self.driven, self.lost_ticks = True, 0
            return False
        self.lost_ticks += 1
        # nobody has driven yet: keep waiting for the person to start
        return self.driven and self.lost_ticks >= INPUT_GONE_TICKS


def check_commander(commander: str, robot, ticks: int, faulted: bool = False) -> None:
    """One line, not a silent dead recording, when the robot obeys someone else or has
    faulted (its states flag FLAG_FAULT; robot/info says why)."""
    if faulted:
        try:
            why = robot.info(refresh=True).parameters.get("fault", "") or "see robot/info"
        except Exception as exc:  # the line must come out whatever the robot answers
            why = f"robot/info: {exc}"
        raise RobotFaulted(robot.robot, why)
    if ticks >= REFUSED_TICKS and commander and commander != robot.client:
        raise CommandRefused(
            f"robot {robot.robot!r} is commanded by {commander}: our commands are refused "
            "(one commander at a time); stop that client, or record with it"
        )


def _shown(path: Path) -> str:
    """A path for provenance: relative to the repository when it is one of its files (the
    shipped scripts), so a report names no machine's checkout."""
    try:
        return Path(path).resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(path)


def robot_mode(env: Live) -> bool:
    """True if the endpoint runs the law itself (RobotInfo.modes has "feedforward")."""
    return "feedforward" in env.robot.info().modes


def _drain(
    sub: zenoh.Subscriber,
    handler: Callable[[bytes], None],
    name: str,
    rt_priority: int | None = None,
) -> threading.Thread:
    """A thread blocked in the subscriber's channel: it wakes when a sample arrives (no
    polling) and runs `handler` outside Zenoh's threads. It ends when `sub` is undeclared.
    Only samples put on exactly the subscribed key count: a put on a wildcard expression that
    merely reaches it (flextrack/*/teleop/desired, flextrack/**) is not a setpoint."""
    key = str(sub.key_expr)

    def run() -> None:
        if rt_priority:
            try_realtime_priority(rt_priority)
        for sample in sub:
            if str(sample.key_expr) != key:
                continue
            try:
                handler(sample.payload.to_bytes())
            except DecodeError:
                continue
            except Exception:  # a bug in one sample must not stop the run
                log.exception("teleop loop: handler %s failed", name)

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread


class _States:
    """Every JointState the robot publishes, with its arrival time, and the newest q."""

    def __init__(
        self, session: zenoh.Session, robot: str, joints: int, rt_priority: int | None = None
    ):
        self.position: np.ndarray | None = None
        self.commander = ""  # the robot's command lease holder, as its state says
        self.fault = False  # the newest state flags FLAG_FAULT
        self.log: list[tuple[float, JointState]] = []
        self._dims = {"J": joints}
        self._sub = session.declare_subscriber(
            keys.robot_state(robot), zenoh.handlers.RingChannel(1024)
        )  # drop-oldest: a flood never blocks the session's receive path, as a full FIFO did
        self._thread = _drain(self._sub, self._on_state, "teleop-state", rt_priority)

    def _on_state(self, payload: bytes) -> None:
        state = decode(payload, JointState, self._dims)
        self.position, self.commander = state.position, state.commander
        self.fault = bool(state.flags & FLAG_FAULT)
        self.log.append((time.time(), state))

    def close(self) -> None:
        self._sub.undeclare()
        self._thread.join(timeout=1.0)


def _play_twists(
    session: zenoh.Session,
    robot: str,
    script: TwistScript,
    stop: threading.Event,
    published: list[float],
    rt_priority: int | None = None,
) -> None:
    if rt_priority:
        try_realtime_priority(rt_priority)
    pub = session.declare_publisher(
        keys.teleop_twist(robot), priority=zenoh.Priority.REAL_TIME, express=True
    )

    def work(k: int, _now: float) -> bool:
        sample = script.sample_at(k / RATE_HZ)
        if sample is None:
            return True  # script over: the teleop service sees the input stream lost -> v_d = 0
        published.append(time.time())
        pub.put(encode(Twist(seq=k + 1, stamp=now(), twist=sample[0], deadman=sample[1])))
        return False

    try:
        run_periodic(work, 1.0 / RATE_HZ, stop.is_set)
    finally:
        pub.undeclare()


def _record_from_states(
    states: list[tuple[float, JointState]],
    desired: dict[int, np.ndarray],
    feedforward: dict[int, np.ndarray],
    use_feedforward: bool,
    sample_of: Callable[[int], int] = int,
) -> tuple[RealtimeRecord, dict[int, JointState]]:
    """The run as the robot played it: the first state that applied index n (command_seq)
    gives q_c(n) (after safety) and the response q one tick later. Indices whose q_d never
    arrived (the robot held) have no row, so rows follow the received q_d stream; each
    row's `index` is sample_of(n), the q_d sample it played."""
    applied: dict[int, JointState] = {}
    for _, s in states:
        if s.command_seq in desired and s.command_seq not in applied:
            applied[s.command_seq] = s
    record = RealtimeRecord()
    falling_back = False
    # the robot flags a tick that lacked q_f (baseline law) or q_d too (it held); a baseline
    # run sends q_f = q_d, so there the flag means the robot held the arm
    missing, back = (
        ("no q_f, baseline feedback", "q_f back, compensation resumed")
        if use_feedforward
        else ("no q_d in time, the robot held", "q_d back")
    )
    stopped = False
    for n in sorted(applied):
        s = applied[n]
        held = bool(s.flags & FLAG_STOPPED)  # the operator let go: the robot held its pose
        late = bool(s.flags & FLAG_FEEDFORWARD_LATE) and not held
        if late != falling_back:
            linear = use_feedforward and bool(s.flags & FLAG_FEEDFORWARD_LINEAR)
            why = "no q_f, the robot's linear FIR + feedback" if linear else missing
            record.events.append(f"sample {n}: {why if late else back}")
            falling_back = late
        if held != stopped:
            record.events.append(f"sample {n}: {'stopped: held' if held else 'motion resumed'}")
            stopped = held
        q_f = feedforward.get(n) if use_feedforward and not late else None
        # a held tick's reference is the pose held (what the arm was asked to do)
        q_d = s.applied if held else desired[n]
        record.desired.append(q_d)
        record.feedforward.append(q_d if held or q_f is None else q_f)
        record.command.append(s.applied)
        record.actual.append(s.position)
        record.fallback.append(late)
        record.stopped.append(held)
        record.index.append(sample_of(n))
    return record, applied


def feedforward_levels(applied: dict[int, JointState]) -> dict[str, int]:
    """Ticks per feedforward level from the robot's flags on the states that applied each
    index: learned (no flag), linear (late, the robot's linear filter), none (late: q_f = q_d,
    or the robot held for lack of q_d); held (a stop: the operator let go, no law ran)."""
    levels = {"learned": 0, "linear": 0, "none": 0, "held": 0}
    for s in applied.values():
        if s.flags & FLAG_STOPPED:
            levels["held"] += 1
        elif not s.flags & FLAG_FEEDFORWARD_LATE:
            levels["learned"] += 1
        elif s.flags & FLAG_FEEDFORWARD_LINEAR:
            levels["linear"] += 1
        else:
            levels["none"] += 1
    return levels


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


class _CompensatedRun:
    """One live run: every handler runs in the drain thread of the sample that triggers it.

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
    ):
        self.env, self.gain, self.use_feedforward, self.robot = env, gain, use_feedforward, robot
        self.gate = gate or LiveGate(live=False)  # one q_d source; the live input going away
        self.input_gone = False
        self.client = env.robot.commander_id()  # the lease: our FeedforwardCommands name us
        self.delay = lookahead + slack
        self.lookahead = lookahead
        session, rid = env.node.session, env.robot.robot
        self.joints = len(env.robot.info().joint_names)
        self.stream = uuid.uuid4().hex[:8]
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
        rt = {"priority": zenoh.Priority.REAL_TIME, "express": True}
        self.stream_pub = session.declare_publisher(keys.stream_desired(rid, self.stream), **rt)
        self.states = _States(session, rid, self.joints, rt_priority)
        self._subs = [
            session.declare_subscriber(keys.teleop_desired(rid), zenoh.handlers.RingChannel(1024)),
            session.declare_subscriber(
                keys.stream_feedforward(rid, self.stream), zenoh.handlers.RingChannel(1024)
            ),
        ]
        self._threads = [
            _drain(self._subs[0], self._on_desired, "teleop-desired", rt_priority),
            _drain(self._subs[1], self._on_feedforward, "teleop-feedforward", rt_priority),
        ]

    def _send_robot(self, n: int, q_d: np.ndarray, q_f: np.ndarray | None) -> None:
        # source: the teleop's stops hold this stream, never a replay's
        self.env.robot.send_feedforward(n, q_d, q_f, self.gain, self.delay, source=self.gate.source)

    def _on_desired(self, payload: bytes) -> None:
        msg = decode(payload, DesiredSetpoint, {"J": self.joints})
        arrival = time.time()
        with self.lock:
            if self.closed or not self.gate.accept(msg):
                return
            if self.gate.input_gone(msg):
                self.input_gone = True
                self.tick.set()
                return
            if self.first_seq is None:
                self.first_seq = msg.seq
            t = msg.seq - self.first_seq
            if t in self.desired or t < 0:
                return  # a repeated or older q_d: the teleop restarted its count
            self.desired[t] = msg.position
            self.order.append(t)
            self.desired_at[t] = arrival
            self.desired_stamp[t] = msg.stamp
        self.stream_pub.put(
            encode(StreamSample(seq=t, stamp=now(), position=msg.position, reset=t == 0))
        )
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

    def _on_feedforward(self, payload: bytes) -> None:
        ff = decode(payload, FeedforwardSample, {"J": self.joints})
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
            end = StreamSample(seq=last + 1, stamp=now(), position=self.desired[last], end=True)
            self.stream_pub.put(encode(end))
        time.sleep((self.delay + 3) / RATE_HZ if self.robot else 1.0 / RATE_HZ)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        for thread in self._threads:
            thread.join(timeout=1.0)
        self.states.close()
        self.stream_pub.undeclare()

    def result(self) -> RealtimeRun:
        if self.robot:
            record, applied = _record_from_states(
                self.states.log, self.desired, self.feedforward, self.use_feedforward
            )
        else:
            last = self.desired[self.order[-1]] if self.order else None
            self.tracker.finish(self.states.position if self.states.position is not None else last)
            record, applied = self.tracker.record, {}
        states_lost, missed, missed_at = state_losses(self.states.log)
        lost = {
            "desired": (max(self.order) + 1 - len(self.order)) if self.order else 0,
            "feedforward": sum(n not in self.feedforward for n in self.order)
            if self.use_feedforward
            else 0,
            "robot_states": states_lost if self.robot else 0,
        }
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
            timing=timing, lost=lost, robot_missed_ticks=missed if self.robot else 0,
            source=self.gate.source,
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
    run = _CompensatedRun(env, gain, lookahead, slack, use_feedforward, robot, rt_priority, gate)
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


def _teleop_announced(env: Live, source: str) -> bool:
    """Is the run's q_d source (any teleop service before the first q_d) still announced?"""
    found = discover(env.node.session, "teleop", env.robot.robot, timeout=0.3)
    return any(s.instance == source for s in found) if source else bool(found)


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
        target=_play_twists,
        args=(env.node.session, env.robot.robot, script, stop, published, rt_priority),
        daemon=True,
    )
    player.start()
    return player


def _relay_until_end(
    run: _CompensatedRun,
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
            if silent < QD_GONE_S and _teleop_announced(env, run.gate.source):
                if silent == QD_TIMEOUT_S:
                    log(
                        f"teleop: no q_d for {QD_TIMEOUT_S:g} s, but the teleop service is still "
                        f"announced (a stalled host?): waiting up to {QD_GONE_S:g} s"
                    )
                if t_end is not None and time.monotonic() >= t_end:
                    return "duration"
                continue
            if scripted:
                raise RuntimeError(f"no q_d from the teleop service for {silent:g} s")
            if run.order:
                return f"the teleop service stopped sending q_d ({silent:g} s without any)"
            return f"no q_d from a teleop service for {silent:g} s"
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


def run_baseline_replay(
    env: Live,
    desired_stream: np.ndarray,
    gain: float,
    lookahead: int,
    slack: int = DEFAULT_SLACK,
    feedforward: np.ndarray | None = None,
    stream_index: np.ndarray | None = None,
) -> RealtimeRun:
    """The same q_d stream at 100 Hz with q_f = q_d, the law where the compensated run had
    it, on the same delayed reference (lookahead + `slack` ticks), paced by the drift-free
    loop. Ctrl-C stops it early and keeps what was replayed (`ended` says so). With
    `feedforward` (row n for q_d row n, computed beforehand) the replay plays that q_f
    instead. Ticks the robot had no q_d for (it held) are the record's fallback ticks.
    `stream_index` (the compensated run's) names each row's q_d sample in the record."""
    robot = robot_mode(env)
    delay = lookahead + slack
    joints = len(env.robot.info().joint_names)
    states = _States(env.node.session, env.robot.robot, joints)
    tracker = CompensatedTracker(gain, delay, use_feedforward=feedforward is not None)
    if robot:
        work = _send_ahead(env, states, desired_stream, feedforward, gain, delay)
    else:
        work = _command_each_tick(env, states, tracker, desired_stream, feedforward)
    ended, fault = "replayed", ""
    settle_heap()
    try:
        if len(desired_stream):
            run_periodic(work, 1.0 / RATE_HZ, lambda: False)
        # the last sample's own period, then (robot mode) the robot's playout delay
        time.sleep(((delay if robot else slack) + 4) / RATE_HZ)
    except KeyboardInterrupt:
        ended = "Ctrl-C"
    except RobotFaulted as exc:  # the robot holds the arm: the replay ends, its ticks kept
        ended, fault = FAULTED, str(exc)
    finally:
        states.close()
    record = _replay_record(robot, states, tracker, desired_stream, feedforward, stream_index)
    return RealtimeRun(
        record, desired_stream, np.array([]), mode="robot" if robot else "coordinator",
        delay_ticks=delay, ended=ended, fault=fault,
    )  # fmt: skip


def _send_ahead(
    env: Live,
    states: _States,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
    gain: float,
    delay: int,
) -> Callable[[int, float], bool]:
    """The replay's tick in robot mode: at loop tick k every sample up to index k is sent.

    The robot plays index i at a fixed tick, `delay` ticks after the stream's first command
    (shared/feedforward_mode.py), and drops a sample that comes after it. Sending one sample
    per tick and never catching up (as the replay did) left every sample after a stall of
    the coordinator longer than that behind: the robot held the arm to the end of the
    replay (the walkthrough's "baseline did not move"). Here the samples a stall delayed go
    out at once: the robot buffers them by index and plays each at its own tick, so this
    burst is never applied as one, and every later sample is on time again."""
    sent = 0
    env.robot.commander_id()  # the lease, claimed before the clock starts

    def work(k: int, _now: float) -> bool:
        nonlocal sent
        while sent <= min(k, len(desired) - 1):
            i, sent = sent, sent + 1
            q_f = desired[i] if feedforward is None else feedforward[i]
            env.robot.send_feedforward(i, desired[i], q_f, gain, delay)
        check_commander(states.commander, env.robot, sent, states.fault)
        return sent >= len(desired)

    return work


def _command_each_tick(
    env: Live,
    states: _States,
    tracker: CompensatedTracker,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
) -> Callable[[int, float], bool]:
    """The replay's tick in coordinator mode (an endpoint without the feedforward mode):
    the law here, one sample per tick. A position command is applied when it arrives, so a
    stall costs time, never a burst."""
    played = iter(range(len(desired)))

    def work(_k: int, _now: float) -> bool:
        i = next(played)
        tracker.add_desired(desired[i])
        a = tracker.reference_index()
        if feedforward is not None and a >= 0:
            tracker.add_feedforward(a, feedforward[a])
        measured = states.position if states.position is not None else desired[i]
        q_c = tracker.command(measured)
        env.robot.send_command(desired[0] if q_c is None else q_c)
        check_commander(states.commander, env.robot, i, states.fault)
        return i + 1 >= len(desired)

    return work


def _replay_record(
    robot: bool,
    states: _States,
    tracker: CompensatedTracker,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
    stream_index: np.ndarray | None,
) -> RealtimeRecord:
    if robot:
        use_ff = feedforward is not None
        ff = dict(enumerate(feedforward)) if use_ff else {}
        sample_of = int if stream_index is None else (lambda i: int(stream_index[i]))
        return _record_from_states(states.log, dict(enumerate(desired)), ff, use_ff, sample_of)[0]
    if len(desired):
        tracker.finish(states.position if states.position is not None else desired[-1])
    return tracker.record


def stream_lookahead(env: Live) -> int:
    """Ticks between q_d(t) arriving and q_f(t - lookahead) being available (T/2 - 1 for
    T = 50), as the inference service reports it for its loaded inverse model."""
    model = env.inference.info().models.get("inverse")
    if not model:
        raise RuntimeError(
            "the inference service has no inverse model loaded: run `flextrack train inverse`"
        )
    if "lookahead" in model:
        return int(model["lookahead"])
    return int(model["window"]) // 2 - 1


def settle(env: Live, q0: np.ndarray) -> None:
    """Robot at rest at q0 and the teleop integrator restarted there."""
    env.robot.reset(q0)
    msg = ResetRequest(seq=1, stamp=now(), position=q0)
    request(
        env.node.session,
        keys.teleop_reset(env.robot.robot),
        msg,
        DesiredSetpoint,
        10.0,
        {"J": len(q0)},
    )


def teleop_info(env: Live) -> TeleopInfo:
    """The teleop service's loop counters (keys.teleop_info; the first teleop that answers)."""
    msg = InfoRequest(seq=1, stamp=now())
    return request(env.node.session, keys.teleop_info(env.robot.robot), msg, TeleopInfo, 5.0)


def reference_delay_ms(run: RealtimeRun) -> dict:
    """q_d(n) reaching the coordinator -> q_c(n) applied at the robot (robot mode), ms."""
    applied, arrived = run.timing.get("applied_stamp", {}), run.timing.get("desired_at")
    d = [applied[n] - arrived[n] for n in applied if arrived is not None and n in arrived]
    if not d:
        return {}
    a = np.asarray(d) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def run_teleop_study(
    ctx,
    env: Live,
    gain: float,
    log: Callable[[str], None] = print,
    script_path: Path | None = None,
    slack: int | None = None,
) -> StudyResult:
    """Table IV: baseline vs real-time BRNN + feedback on one teleoperated trajectory. The
    jitter slack is measured on this host at the start (runs/slack.py) unless given."""
    arm = load_arm()
    script = load_script(script_path or DEFAULT_SCRIPT)
    lookahead = stream_lookahead(env)
    slack, slack_choice = resolve_slack(env, lookahead, slack, lambda m: log(f"teleop: {m}"))
    delay = lookahead + slack
    where = "at the robot (feedforward mode)" if robot_mode(env) else "in the coordinator"
    log(
        f"teleop: {script.duration_s:.0f} s scripted session; reference delay {delay} ticks "
        f"({delay * 1e3 / RATE_HZ:.0f} ms) = BRNN lookahead {lookahead} + jitter slack {slack}; "
        f"control law {where}"
    )
    settle(env, arm.home)
    rt = getattr(ctx, "rt_priority", 0) or None
    compensated = _probed_compensated_run(env, script, gain, lookahead, slack, rt, log)
    provenance = {
        "gain": gain,
        "script": _shown(script_path or DEFAULT_SCRIPT),
        "lookahead": lookahead,
        "slack": slack,
        "slack_choice": slack_choice,
        "reference_delay_ticks": delay,
        "reference_delay_ms": delay * 1e3 / RATE_HZ,
        "control_law": compensated.mode,
    }
    if compensated.fault:
        raise partial_teleop_study(compensated, gain, provenance, compensated.fault, log)
    if (gone := inference_gone(env)) is not None:
        why = f"the inference service stopped answering during the compensated run ({gone})"
        raise partial_teleop_study(compensated, gain, provenance, why, log)
    runs: dict[str, RealtimeRun] = {}
    try:
        env.robot.reset(arm.home)
        stream, index = compensated.desired_stream, compensated.stream_index
        runs["baseline"] = unfaulted(run_baseline_replay(env, stream, gain, lookahead, slack,
                                                          stream_index=index))  # fmt: skip
        log("teleop: replaying the baseline again (the run-to-run noise floor)")
        env.robot.reset(arm.home)
        runs[FLOOR_REPEAT] = unfaulted(
            run_baseline_replay(env, stream, gain, lookahead, slack, stream_index=index)
        )
        _linear_replay(env, compensated, runs, gain, lookahead, slack, log)
    except FlextrackError as exc:
        why = f"a replay failed: {exc}"
        raise partial_teleop_study(compensated, gain, provenance, why, log) from exc
    runs["brnn_realtime"] = compensated
    return teleop_study(runs, gain, provenance, STUDIES["teleop"].title)


def unfaulted(run: RealtimeRun) -> RealtimeRun:
    """`run`, unless the robot's fault ended it (then FaultedRun with the robot's line)."""
    if run.fault:
        raise FaultedRun(run.fault)
    return run


class FaultedRun(FlextrackError, RuntimeError):
    """A run the robot's fault ended (its message: the robot's one line)."""


def _linear_replay(
    env: Live,
    compensated: RealtimeRun,
    runs: dict[str, RealtimeRun],
    gain: float,
    lookahead: int,
    slack: int,
    log: Callable[[str], None],
) -> None:
    """The linear FIR baseline, when inference has one: it sees the same centred window as
    the streaming BRNN, so filtering the recorded stream whole and replaying it with the same
    delayed reference is what a streamed linear filter would have commanded. Skipped with a
    line when inference stopped answering after the compensated run."""
    try:
        if "linear" not in env.inference.info().models:
            return
        log("teleop: replaying with the linear FIR baseline")
        q_f = env.inference.filter(compensated.desired_stream, model="linear").feedforward
    except FlextrackError as exc:
        log(f"teleop: linear FIR replay skipped: the inference service did not answer ({exc})")
        return
    env.robot.reset(load_arm().home)
    runs["linear"] = unfaulted(run_baseline_replay(
        env, compensated.desired_stream, gain, lookahead, slack, feedforward=q_f,
        stream_index=compensated.stream_index,
    ))  # fmt: skip


def inference_gone(env: Live, timeout_s: float = 2.0) -> str | None:
    """None while the inference service answers its info endpoint, else why not."""
    msg = InfoRequest(seq=1, stamp=now())
    try:
        request(env.node.session, keys.inference_info(env.robot.robot), msg, ModelInfo, timeout_s)
    except FlextrackError as exc:
        return str(exc)
    return None


def partial_teleop_study(
    compensated: RealtimeRun,
    gain: float,
    provenance: dict,
    why: str,
    log: Callable[[str], None],
) -> StudyInterrupted:
    """The compensated run alone, marked partial, in a StudyInterrupted for the caller to
    save (as teleop_partial): what was recorded is kept when the replays cannot run."""
    compensated.ended = f"{compensated.ended}; partial: {why}".lstrip("; ")
    study = teleop_study({"brnn_realtime": compensated}, gain, provenance,
                         STUDIES["teleop"].title + " (partial: compensated run only)")  # fmt: skip
    study.runs["brnn_realtime"].notes["partial"] = why
    log(
        f"teleop: {why}; keeping the compensated run ({len(compensated.record.command)} ticks, "
        f"{sum(compensated.record.fallback)} fallback ticks), marked partial; baseline replay "
        "skipped: run the teleop study again once the services are back"
    )
    return interrupted(study, why)


def _probed_compensated_run(
    env: Live,
    script: TwistScript,
    gain: float,
    lookahead: int,
    slack: int,
    rt: int | None,
    log: Callable[[str], None],
) -> RealtimeRun:
    """The study's compensated run with the host stall probe beside it, and its log line."""
    probe = HostStallProbe.start(script.duration_s + 60.0, rt + 1 if rt else 0)
    try:
        run = run_compensated(env, script, gain, lookahead, log=log, slack=slack, rt_priority=rt)
    finally:
        host = probe.stop()
    run.host_stalls = host
    measured = reference_delay_ms(run)
    log(
        f"teleop: compensated run done, {sum(run.record.fallback)} fallback ticks"
        f"{_host_share(run)}{_levels_text(run)}, reference delay "
        + (f"{measured['p50_ms']:.0f} ms measured (p99 {measured['p99_ms']:.0f} ms)"
           if measured else f"{(lookahead + slack) * 1e3 / RATE_HZ:.0f} ms")
        + "; replaying baseline"
    )  # fmt: skip
    return run


def host_attribution(run: RealtimeRun) -> dict | None:
    """The run's fallback ticks and robot missed ticks that followed a host stall, if the
    stall probe ran beside it (runs/host_stalls.py)."""
    if run.host_stalls is None:
        return None
    return attribute_to_host(run.fallback_at(), run.timing.get("robot_missed_at", []),
                             run.host_stalls)  # fmt: skip


def _levels_text(run: RealtimeRun) -> str:
    """' (robot played: learned N, linear N, none N)' when the robot counted them."""
    if not run.levels:
        return ""
    return " (robot played: " + ", ".join(f"{k} {v}" for k, v in run.levels.items()) + ")"


def _host_share(run: RealtimeRun) -> str:
    """' (N after a host freeze)' for the log line, or '' when nothing fell back."""
    attributed = host_attribution(run)
    if not attributed or not attributed["fallback_ticks"]:
        return ""
    return f" ({attributed['fallback_after_host_stall']} after a host freeze)"


def _aligned(arrays: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """Every run's rows at the q_d samples all of them played (by `index`), so row i of each
    is one and the same q_d sample; runs without indices are left as they are (rows)."""
    if any(len(a["index"]) != len(a["actual"]) or not len(a["index"]) for a in arrays.values()):
        return arrays
    common = set.intersection(*(set(a["index"].tolist()) for a in arrays.values()))
    out = {}
    for name, a in arrays.items():
        keep = np.isin(a["index"], list(common))
        order = np.argsort(a["index"][keep], kind="stable")
        out[name] = {k: v[keep][order] for k, v in a.items()}
    return out


FLOOR_REPEAT = "baseline_repeat"  # the second baseline replay: a noise floor, not a method


def teleop_study(
    runs: dict[str, RealtimeRun], gain: float, provenance: dict, title: str
) -> StudyResult:
    """Table IV and Fig. 9 from real-time runs on one q_d stream (method name -> run), cut
    to the shortest; the compensated run adds its lost samples, reference delay, stream
    latency and events. The scripted study and the live session both use it."""
    arm = load_arm()
    arrays = _aligned({name: run.record.arrays() for name, run in runs.items()})
    n = min(len(a["actual"]) for a in arrays.values())
    desired = next(iter(arrays.values()))["desired"][:n]
    study = StudyResult(
        name="teleop", title=title, desired=desired, units="rad",
        axes=list(arm.joint_names), provenance=provenance,
    )  # fmt: skip
    repeat = arrays.pop(FLOOR_REPEAT, None)
    if repeat is not None:  # the baseline twice: half of what differs is noise
        study.floor = noise_floor(arrays["baseline"]["actual"][:n], repeat["actual"][:n])
    for name, rec in arrays.items():
        run = runs[name]
        result = TrackResult(
            desired=desired,
            feedforward=rec["feedforward"][:n],
            command=rec["command"][:n],
            actual=rec["actual"][:n],
            gain=gain,
        )
        notes: dict = {"fallback_ticks": int(rec["fallback"][:n].sum())}
        if name == "brnn_realtime":
            notes |= {"lost_samples": run.lost, "reference_delay": reference_delay_ms(run)}
            notes |= {"feedforward_levels": run.levels} if run.levels else {}
            if run.host_stalls is not None:
                counts = {k: v for k, v in run.host_stalls.items() if k != "stalls"}
                notes |= {"host_stalls": counts, "attributed_to_host": host_attribution(run)}
        if run.latency_ms.size:
            notes |= {
                "events": run.record.events,
                "stream_latency_p50_ms": float(np.percentile(run.latency_ms, 50)),
                "stream_latency_p99_ms": float(np.percentile(run.latency_ms, 99)),
            }
        study.runs[name] = MethodRun(
            name, result.feedforward, result, tracking_error(result.actual, desired), 0.0, notes
        )
    return study
