"""The teleop screen: what a person driving the arm needs to see, updated live (rich).

`Monitor` collects what the teleop process sees (its q_d setpoints, the robot's state, the
keyboard) from any thread; `render(monitor.snapshot(now))` draws one frame from it. Both
are free of Zenoh so the content is testable; `services.teleop.__main__` wires them to
the network and a `rich.live.Live`.

    key map, speed and deadman      what the keys do, how fast, how to stop and quit
    teleop                          who makes q_d (this process, or which service we feed)
    status, reach, limits           the QP's answer: moving / idle / blocked at the workspace
                                    edge, how much of the commanded twist the arm can give,
                                    joints at their limits
    pose, joints                    the tool pose and every joint with its distance to the
                                    nearest limit (measured q; q_d before the robot is seen)
    arm                             whether someone forwards q_d to the robot (the command
                                    lease holder in JointState), held on a stop, replaying,
                                    fallback ticks of this run
    latency                         key -> arm moves (the reference delay) and release -> the
                                    robot holds, measured at the last press and release
    network                         the router connection
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from services.teleop.keyboard import KEY_MAP_TEXT, KeyboardState
from shared.messages import (
    FLAG_FEEDFORWARD_LATE,
    FLAG_STOPPED,
    FLAG_WATCHDOG_HOLD,
    DesiredSetpoint,
    JointState,
)
from shared.robot_description import ArmDescription, load_arm

STATE_STALE_S = 0.5  # no JointState for this long: the robot is not there
REACH_WARN_RATIO = 0.8  # the tool moves at less than this share of the commanded speed
REACH_WARN_DEG = 15.0  # or further off course than this
BLOCKED_RATIO = 0.2  # below this share of the commanded speed the tool is blocked
REPLAY_IDLE_S = 1.0  # our q_d still this long while the arm moves: someone replays a run
MOVING_RAD_S = 0.05  # a joint faster than this moves
NEW_RUN_BACK = 50  # the robot's played index fell back this far: a new stream (a new run)
LIMIT_WARN_RAD = 0.1  # a joint this close to a limit is shown in yellow

GAMEPAD_MAP_TEXT = (
    ("hold LB", "deadman: the arm moves only while LB is held"),
    ("left stick", "tool x / y"),
    ("RT / LT", "tool up / down"),
    ("right stick, d-pad", "roll, pitch / yaw"),
    ("Ctrl-C", "quit"),
)

STATUS_TEXT = {
    "deadman_released": "idle: no key held (hold a key to move)",
    "input_lost": "no input: nothing sends twists",
    "infeasible": "QP infeasible: holding still",
    "solver_error": "QP solver failed: holding still",
    "bad_input": "malformed twist refused: holding still",
}


@dataclass
class Snapshot:
    """Everything one frame shows (copied out of the Monitor under its lock)."""

    robot: str
    device: str  # "keyboard", "gamepad", "network", "script"
    mode: str  # who makes q_d, in words
    now: float
    keyboard: KeyboardState | None = None
    setpoint: DesiredSetpoint | None = None
    setpoint_age_s: float = math.inf
    state: JointState | None = None
    state_age_s: float = math.inf
    followed_ticks: int = 0  # of this run (counters restart when a new stream starts)
    fallback_ticks: int = 0
    stopped_ticks: int = 0
    runs: int = 0  # streams seen (recorded runs and replays)
    key_to_move_ms: float | None = None  # last press -> the arm's setpoint moved
    release_to_hold_ms: float | None = None  # last release -> the robot held
    stop_mrad: float | None = None  # how far the arm went after the last release
    idle_s: float = 0.0  # how long our q_d has not moved
    router: str = ""  # endpoint, "" = unknown
    router_ok: bool = True
    log: list[str] = field(default_factory=list)


class Monitor:
    """Thread-safe sink for what the teleop process sees; `snapshot()` for the screen."""

    def __init__(self, robot: str, device: str, mode: str, keyboard: KeyboardState | None = None):
        self._lock = threading.Lock()
        self.robot, self.device, self.mode, self.keyboard = robot, device, mode, keyboard
        self._setpoint: DesiredSetpoint | None = None
        self._setpoint_t = -math.inf
        self._state: JointState | None = None
        self._state_t = -math.inf
        self._followed = self._fallback = self._stopped = self._runs = 0
        self._last_index = -1
        self._latency = _Latency()
        self.router, self.router_ok = "", True
        self.log: collections.deque[str] = collections.deque(maxlen=4)

    def set_mode(self, mode: str) -> None:
        with self._lock:
            self.mode = mode

    def setpoint(self, msg: DesiredSetpoint, t: float) -> None:
        with self._lock:
            self._setpoint, self._setpoint_t = msg, t
            self._latency.setpoint(moving_setpoint(msg), t)

    def robot_state(self, msg: JointState, t: float) -> None:
        with self._lock:
            if self._state is not None:
                self._latency.state(self._state, msg, t)
            self._state, self._state_t = msg, t
            self._count_run(msg)
            if msg.commander and not msg.flags & FLAG_WATCHDOG_HOLD:
                self._followed += 1
                self._fallback += bool(msg.flags & FLAG_FEEDFORWARD_LATE)
                self._stopped += bool(msg.flags & FLAG_STOPPED)

    def _count_run(self, msg: JointState) -> None:
        """A stream's first played index (or one far behind the last): a new run."""
        n = msg.command_seq
        if n >= 0 and (self._last_index < 0 or n < self._last_index - NEW_RUN_BACK):
            self._runs += 1
            self._followed = self._fallback = self._stopped = 0  # counts are per run
        if n >= 0:
            self._last_index = n

    def snapshot(self, now: float) -> Snapshot:
        with self._lock:
            return Snapshot(
                robot=self.robot, device=self.device, mode=self.mode, now=now,
                keyboard=self.keyboard, setpoint=self._setpoint,
                setpoint_age_s=now - self._setpoint_t, state=self._state,
                state_age_s=now - self._state_t, followed_ticks=self._followed,
                fallback_ticks=self._fallback, stopped_ticks=self._stopped, runs=self._runs,
                key_to_move_ms=self._latency.key_to_move_ms,
                release_to_hold_ms=self._latency.release_to_hold_ms,
                stop_mrad=self._latency.stop_mrad,
                idle_s=self._latency.idle_s(now), router=self.router, router_ok=self.router_ok,
                log=list(self.log),
            )  # fmt: skip


def moving_setpoint(sp: DesiredSetpoint) -> bool:
    """Our q_d moves on this tick: the QP was asked for (and gave) a nonzero twist."""
    return sp.status == "ok" and sp.commanded is not None and bool(np.any(sp.commanded != 0))


@dataclass
class _Latency:
    """Key -> the robot's setpoint moves, release -> the robot holds (monotonic s)."""

    moving: bool = False
    changed_t: float = -math.inf  # when our q_d started or stopped moving
    waiting: str = ""  # "move" or "hold": what the next robot states are watched for
    key_to_move_ms: float | None = None
    release_to_hold_ms: float | None = None
    released_at: np.ndarray | None = None  # measured q when the last release was seen
    stop_mrad: float | None = None  # how far the arm went after it (most-moving joint)

    def setpoint(self, moving: bool, t: float) -> None:
        if moving != self.moving:
            self.moving, self.changed_t = moving, t
            self.waiting = "move" if moving else "hold"
            self.released_at, self.stop_mrad = None, None if not moving else self.stop_mrad

    def state(self, before: JointState, msg: JointState, t: float) -> None:
        if not self.moving:  # the stop distance: from where the arm was at the release
            if self.released_at is None:
                self.released_at, self.stop_mrad = np.asarray(before.position, float), 0.0
            far = float(np.max(np.abs(np.asarray(msg.position) - self.released_at))) * 1e3
            self.stop_mrad = max(self.stop_mrad or 0.0, far)
        if self.waiting == "hold" and msg.flags & FLAG_STOPPED:
            self.release_to_hold_ms, self.waiting = (t - self.changed_t) * 1e3, ""
            return
        moved = np.max(np.abs(np.asarray(msg.applied) - before.applied)) > 1e-4
        if self.waiting == "move" and moved and not msg.flags & FLAG_STOPPED:
            self.key_to_move_ms, self.waiting = (t - self.changed_t) * 1e3, ""

    def idle_s(self, now: float) -> float:
        return 0.0 if self.moving else now - self.changed_t


class MonitorLogHandler(logging.Handler):
    """Log records go to the screen's last lines instead of garbling the live display."""

    def __init__(self, monitor: Monitor):
        super().__init__(logging.INFO)
        self.monitor = monitor
        self.setFormatter(logging.Formatter("%(levelname)s %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.monitor.log.append(self.format(record)[:160])


# --- pure judgements -------------------------------------------------------------------------
def reach_warning(sp: DesiredSetpoint | None) -> str:
    """ "" when the arm gives the commanded twist, else what it gives instead."""
    if sp is None or sp.commanded is None or sp.achieved is None or sp.status != "ok":
        return ""
    for part, unit in ((slice(3, 6), "m/s"), (slice(0, 3), "rad/s")):
        want, got = np.asarray(sp.commanded[part]), np.asarray(sp.achieved[part])
        norm = float(np.linalg.norm(want))
        if norm < 1e-6:
            continue
        along = float(got @ want) / norm**2
        cos = float(got @ want) / (norm * max(float(np.linalg.norm(got)), 1e-12))
        angle = math.degrees(math.acos(max(-1.0, min(1.0, cos)))) if np.any(got) else 90.0
        if along < REACH_WARN_RATIO or angle > REACH_WARN_DEG:
            what = "tool" if unit == "m/s" else "tool rotation"
            return (
                f"the {what} moves at {max(along, 0):.0%} of the commanded speed, "
                f"{angle:.0f} deg off course: workspace edge or joint limits"
            )
    return ""


def speed_share(sp: DesiredSetpoint | None) -> float | None:
    """The share of the commanded linear (else angular) speed the tool gets, or None."""
    if sp is None or sp.commanded is None or sp.achieved is None or sp.status != "ok":
        return None
    for part in (slice(3, 6), slice(0, 3)):
        want, got = np.asarray(sp.commanded[part]), np.asarray(sp.achieved[part])
        norm = float(np.linalg.norm(want))
        if norm > 1e-6:
            return max(float(got @ want) / norm**2, 0.0)
    return None


def status_text(sp: DesiredSetpoint | None, age_s: float) -> str:
    if sp is None or age_s > STATE_STALE_S:
        return "no q_d: the teleop service is not publishing"
    if sp.status == "ok":
        if not moving_setpoint(sp):
            return "holding (zero twist)"
        share = speed_share(sp)
        if share is not None and share < BLOCKED_RATIO:
            return (
                f"blocked at the workspace edge: the tool moves at {share:.0%} of the commanded "
                "speed (steer back, or use another direction)"
            )
        return "moving"
    return STATUS_TEXT.get(sp.status, sp.status)


def arm_text(s: Snapshot) -> tuple[str, str]:
    """(style, text) saying whether the arm follows q_d and who commands it."""
    st = s.state
    if st is None or s.state_age_s > STATE_STALE_S:
        return "red", (
            f"no robot state on flextrack/{s.robot}/robot/state: is the emulator or bridge "
            "running? (`flextrack up`)"
        )
    if not st.commander:
        return "yellow", (
            "NOT following: nobody forwards q_d to the robot; run `flextrack teleop` in "
            "another terminal (it records the run)"
        )
    if st.flags & FLAG_WATCHDOG_HOLD:
        return "yellow", f"holding: its commander {st.commander} has stopped sending commands"
    share = s.fallback_ticks / s.followed_ticks if s.followed_ticks else 0.0
    counts = (
        f"run {s.runs}: fallback ticks {s.fallback_ticks} of {s.followed_ticks} ({share:.1%}), "
        f"held {s.stopped_ticks}"
    )
    if st.flags & FLAG_STOPPED:
        return "green", f"stopped: holding where you let go (feedforward off); {counts}"
    if s.idle_s > REPLAY_IDLE_S and np.max(np.abs(st.velocity)) > MOVING_RAD_S:
        return "yellow", (
            f"replaying, keys ignored: {st.commander} plays a recorded run (the baseline), "
            f"not your q_d; {counts}"
        )
    return "green", f"following: commanded by {st.commander}; {counts}"


def pose_text(arm: ArmDescription, q: np.ndarray) -> str:
    """Tool position (m) and orientation (roll, pitch, yaw, deg) in the base frame."""
    R, p = arm.forward_kinematics(q)
    yaw = math.atan2(R[1, 0], R[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    rpy = " ".join(f"{math.degrees(a):+.0f}" for a in (roll, pitch, yaw))
    return f"tool x {p[0]:+.3f} y {p[1]:+.3f} z {p[2]:+.3f} m, roll/pitch/yaw {rpy} deg"


def joints_text(arm: ArmDescription, q: np.ndarray) -> Text:
    """Every joint's value and its distance to the nearest limit (rad); near ones in yellow."""
    text = Text()
    room = np.minimum(q - arm.lower, arm.upper - q)
    for i, (name, value, r) in enumerate(zip(arm.joint_names, q, room, strict=True)):
        short = name.split("_")[-1].upper()
        text.append(f"{i + 1} {short} {value:+.2f} ({r:.2f} to limit)",
                    style="yellow" if r < LIMIT_WARN_RAD else "")  # fmt: skip
        text.append("\n" if i % 4 == 3 else "   ")
    return text


def latency_text(s: Snapshot) -> str:
    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f} ms"

    return (
        f"key -> arm moves {ms(s.key_to_move_ms)} (the reference delay: BRNN lookahead + "
        f"jitter slack); release -> robot holds {ms(s.release_to_hold_ms)}"
        + ("" if s.stop_mrad is None else f", stopped within {s.stop_mrad:.0f} mrad")
    )


# --- the frame -------------------------------------------------------------------------------
def _keys_table(s: Snapshot) -> Table:
    t = Table.grid(padding=(0, 2))
    t.add_column(style="bold cyan", no_wrap=True)
    t.add_column()
    rows = GAMEPAD_MAP_TEXT if s.device == "gamepad" else KEY_MAP_TEXT
    if s.device in ("keyboard", "gamepad"):
        for key, what in rows:
            t.add_row(key, what)
    else:
        t.add_row("Ctrl-C", f"quit (input: {s.device})")
    return t


def _deadman_text(s: Snapshot) -> str:
    kb = s.keyboard
    if s.device == "gamepad":
        return "deadman: hold LB; releasing it stops the arm at once"
    if kb is None:
        return "deadman: as sent by the input (Twist.deadman)"
    if kb.releases:
        return "deadman: a key moves the arm while held (your terminal reports releases)"
    return (
        f"deadman: a key moves the arm while held; releasing stops within "
        f"{kb.repeat_hold_s:.2f} s, a single tap moves {kb.first_hold_s:.1f} s; no other key"
    )


_ARM: list[ArmDescription] = []


def _arm() -> ArmDescription:
    if not _ARM:
        _ARM.append(load_arm())
    return _ARM[0]


def _shown_q(s: Snapshot) -> np.ndarray | None:
    """The measured q when the robot is seen, else our q_d."""
    if s.state is not None and s.state_age_s <= STATE_STALE_S:
        return np.asarray(s.state.position, float)
    return None if s.setpoint is None else np.asarray(s.setpoint.position, float)


def render(s: Snapshot) -> Panel:
    """One frame of the teleop screen."""
    body = Table.grid(padding=(0, 1))
    body.add_column(style="bold", no_wrap=True, min_width=8)
    body.add_column()
    body.add_row("teleop", s.mode)
    body.add_row("keys", _keys_table(s))
    body.add_row("", _deadman_text(s))
    kb = s.keyboard
    if kb is not None:
        held = " ".join(kb.active(s.now)) or "-"
        body.add_row(
            "speed",
            f"linear {kb.linear_speed:.3f} m/s, angular {kb.angular_speed:.2f} rad/s, joint "
            f"{kb.joint_speed:.2f} rad/s {'+' if kb.joint_sign > 0 else '-'} (+ / - to change)"
            f"   held: {held}",
        )
        body.add_row(
            "jog",
            f"frame {kb.frame} (t)   step jog {'ON' if kb.step else 'off'} (x)   hold timing "
            f"{kb.first_hold_s:.2f} / {kb.repeat_hold_s:.2f} s ([ / ])",
        )
    sp = s.setpoint
    body.add_row("status", status_text(sp, s.setpoint_age_s))
    reach = reach_warning(sp)
    body.add_row("reach", Text(f"WARNING: {reach}", style="yellow") if reach else Text("ok"))
    limits = ", ".join(sp.at_limit) if sp is not None and sp.at_limit else ""
    body.add_row(
        "limits",
        Text(f"WARNING: at the joint limit: {limits}", style="yellow") if limits else Text("ok"),
    )
    q = _shown_q(s)
    if q is not None:
        arm_desc = _arm()
        body.add_row("pose", pose_text(arm_desc, q))
        body.add_row("joints", joints_text(arm_desc, q))
    style, arm = arm_text(s)
    body.add_row("arm", Text(arm, style=style))
    body.add_row("latency", latency_text(s))
    net = f"router {s.router or '?'} " + ("connected" if s.router_ok else "LOST")
    body.add_row("network", Text(net, style="" if s.router_ok else "bold red"))
    parts: list = [body]
    if s.log:
        parts.append(Text("\n".join(s.log), style="dim"))
    return Panel(Group(*parts), title=f"flextrack teleop - robot {s.robot} - {s.device}")
