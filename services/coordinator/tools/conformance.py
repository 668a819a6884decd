"""Conformance check of a live robot endpoint against docs/protocol.md ("Robot endpoint
contract").

    flextrack check-robot --robot baxter          # pass/fail per point
    flextrack check-robot --robot baxter --json

The check moves the arm only a little: joint 0 by `move_rad` around the pose it finds after
reset, and one over-limit command whose effect the endpoint's rate limit bounds to one tick.
Points: announced, info, arm, reset, state_rate, command_response, clamp, rate_limit,
feedforward (optional mode), bad_commands, stale_dropped, watchdog, limits, step,
trajectory, pose_policy (a reset pose outside the limits is refused, not clamped), fault
(none reported), lease (one commander at a time: a second client, and unsigned commands
under the holder's id, are refused and flagged while the first holds the lease; the second
is accepted once the first has left), halt_on_close (a client that closes mid-stream leaves
the arm holding where the stream left it, the lease free at once), and two drills, run only
with `--drill` (a person makes the robot fail when asked; without it they show as "not run",
not a failure): stale (the robot's state stops: FLAG_FAULT within `stale_bound_s` of the
last fresh state, states still published, commands refused, cleared once it flows again) and
estop (the e-stop pressed: every state faulted and holding, a reset refused with code
"fault" and the reason, streamed commands not applied; after the release and re-enable the
arm holds where it is, or the fault is latched until the endpoint restarts, as the bridge's
is for an e-stop it cannot see).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import zenoh

from services.coordinator.tools.robot_probe import Commander, StateRecorder
from shared import keys
from shared.codec import DecodeError, encode
from shared.messages import (
    FLAG_CLAMPED,
    FLAG_FAULT,
    FLAG_FEEDFORWARD_LATE,
    FLAG_NOT_COMMANDER,
    FLAG_RATE_LIMITED,
    FLAG_STALE_DROPPED,
    FLAG_STALE_STATE,
    FLAG_WATCHDOG_HOLD,
    InfoRequest,
    JointCommand,
    JointState,
    ResetRequest,
    RobotInfo,
    TrajectoryRequest,
    TrajectoryResponse,
)
from shared.periodic import run_periodic
from shared.robot import state_losses
from shared.robot_description import ArmDescription
from shared.robot_endpoint import RATE_HZ, WATCHDOG_TIMEOUT_S
from shared.transport import NoReply, RemoteError, discover, request

ROBOT_SERVICES = ("robot_emulator", "rr_bridge")


@dataclass(frozen=True)
class ConformanceConfig:
    """Tolerances and durations of the check (defaults: the contract's numbers)."""

    rate_hz: float = RATE_HZ  # contract: state and command rate, Hz
    rate_tolerance: float = 0.1  # relative deviation of the measured state rate allowed
    stream_s: float = 1.5  # real-time stream used for rate and response, s
    move_rad: float = 0.05  # joint-0 move of the response check, rad (small: real arms)
    min_moved: float = 0.3  # fraction of move_rad the measured joint must follow
    watchdog_timeout_s: float = (
        WATCHDOG_TIMEOUT_S  # contract: hold after this long without commands
    )
    watchdog_wait_s: float = 0.6  # how long the check stops commanding, s
    limit_tolerance: float = 1e-3  # measured positions may overshoot limits by this, rad
    query_timeout_s: float = 10.0  # per query; a real robot's reset is a slow move
    drill_wait_s: float = 30.0  # a drill's fault (or its clearing) must show within this, s
    # stale or silent state -> FLAG_FAULT within this, s: the contract's 0.25 s stale bound,
    # 0.5 s silent link or call deadline, plus slack (a frozen baxter_rr server measured
    # 1.03 s: Robot Raconteur's request timeout fires on its own timer, later than set)
    stale_bound_s: float = 1.5


@dataclass
class CheckResult:
    name: str  # contract point
    passed: bool
    detail: str  # what was measured, or why it failed
    value: float | None = None  # the headline number, if any (e.g. Hz)
    ran: bool = True  # False: not tested (a drill point without --drill); not a failure


def _ok(name: str, passed: bool, detail: str, value: float | None = None) -> CheckResult:
    return CheckResult(name, bool(passed), detail, None if value is None else float(value))


Drill = Callable[[str], None]  # asks for a fault: "stale", "resume", "estop", "release"


def _announced(session, robot: str, attempts: int = 3) -> list:
    """The robot services announcing `robot`. A liveliness query of 1 s on a router that has
    just started a session now and then returns nothing (seen on a loaded 2-core host while
    the same token was visible to wait_for_service a moment before): asked up to 3 times."""
    for _ in range(attempts):
        found = [s for s in discover(session, robot=robot, timeout=1.0)
                 if s.service in ROBOT_SERVICES]  # fmt: skip
        if found:
            return found
    return []


def run_conformance(
    session: zenoh.Session,
    robot: str,
    arm: ArmDescription | Sequence[ArmDescription] | None = None,
    config: ConformanceConfig | None = None,
    drill: Drill | None = None,
) -> list[CheckResult]:
    """Run every contract point against `flextrack/<robot>/robot/**`; never raises for a
    non-conforming robot (that is a failed point), only for a broken network. `drill`
    (optional) makes the robot fail on request, for the `stale` and `estop` points: a person
    at the arm (`flextrack check-robot --drill` prompts them), or a test's fake."""
    cfg = config or ConformanceConfig()
    results: list[CheckResult] = []
    found = _announced(session, robot)
    results.append(
        _ok(
            "announced",
            bool(found),
            ", ".join(f"{s.service}/{s.instance}" for s in found)
            or f"no {' or '.join(ROBOT_SERVICES)} liveliness token for robot {robot!r}",
        )
    )
    try:
        info = request(
            session, keys.robot_info(robot), InfoRequest(), RobotInfo, cfg.query_timeout_s
        )
    except (NoReply, RemoteError, DecodeError) as exc:
        results.append(_ok("info", False, f"robot/info: {exc}; remaining points skipped"))
        return results
    results.append(_check_info(info))
    J = len(info.joint_names)
    if arm is not None:
        results.append(check_arm(info, (arm,) if isinstance(arm, ArmDescription) else arm))
    recorder = StateRecorder(session, robot)
    first = Commander(session, robot, cfg.rate_hz, name="check-robot")
    second = Commander(session, robot, cfg.rate_hz, name="check-robot-2")
    last: Commander | None = None
    try:
        points, hold = _realtime_points(session, robot, info, recorder, first, cfg, J)
        results += points
        if hold is not None:
            results.append(_feedforward_point(session, robot, info, recorder, cfg, hold, first))
            results += _lockstep_points(session, robot, info, cfg, hold, first)
            results.append(_pose_point(session, robot, info, cfg, first))
            results.append(_fault_point(session, robot, info, recorder, cfg))
            results.append(_lease_point(session, robot, recorder, first, second, hold, cfg))
            results.append(_halt_on_close_point(recorder, second, hold, cfg))
            last = Commander(session, robot, cfg.rate_hz, name="check-robot-3")
            results += _drill_points(session, robot, info, recorder, last, cfg, drill)
    finally:
        # leave the arm where the check found it (at its reset pose), then let go
        last = next((c for c in (first, second, last) if c is not None and c.token), first)
        with contextlib.suppress(NoReply, RemoteError, DecodeError):
            reset = last.signed(ResetRequest(0, time.time(), client=last.client))
            request(session, keys.robot_reset(robot), reset, JointState, cfg.query_timeout_s)
        for c in (first, second, last):
            if c is not None:
                c.close()
        recorder.close()
    return results


def check_arm(info: RobotInfo, arms: Sequence[ArmDescription]) -> CheckResult:
    """The "arm" point: the endpoint's joint names pick one of the known `arms`, and its
    limits and fingerprint are that arm's."""
    known = ", ".join(a.robot_model for a in arms)
    arm = next((a for a in arms if list(a.joint_names) == list(info.joint_names)), None)
    if arm is None:
        names = info.joint_names
        short = f"{names[0]}..{names[-1]}" if names else "none"
        return _ok("arm", False, f"{info.model!r} joints {short} are none of {known}")
    problems = [
        what
        for what, theirs, ours in (
            ("lower", info.lower, arm.lower),
            ("upper", info.upper, arm.upper),
            ("velocity_limit", info.velocity_limit, arm.velocity_limit),
        )
        if np.shape(theirs) != np.shape(ours) or not np.allclose(theirs, ours, atol=1e-6)
    ]
    if info.fingerprint != arm.fingerprint():
        problems.append(f"fingerprint {info.fingerprint!r} (ours {arm.fingerprint()!r})")
    detail = f"{arm.robot_model}: " + (
        "joint names, limits and fingerprint match" if not problems else "differs in "
    )
    return _ok("arm", not problems, detail + ", ".join(problems))


def _check_info(info: RobotInfo) -> CheckResult:
    J = len(info.joint_names)
    problems = []
    if not (len(info.lower) == len(info.upper) == len(info.velocity_limit) == J > 0):
        problems.append("limit arrays and joint_names differ in length")
    elif np.any(info.lower >= info.upper) or np.any(info.velocity_limit <= 0):
        problems.append("need lower < upper and velocity_limit > 0")
    if "realtime" not in info.modes:
        problems.append(f"modes {info.modes} lack 'realtime'")
    if info.rate_hz <= 0:
        problems.append(f"rate_hz {info.rate_hz}")
    detail = "; ".join(problems) or (
        f"{info.kind} {info.model!r}, {J} joints, {info.rate_hz:g} Hz, modes {info.modes}"
    )
    return _ok("info", not problems, detail)


def _realtime_points(
    session: zenoh.Session,
    robot: str,
    info: RobotInfo,
    rec: StateRecorder,
    cmd: Commander,
    cfg: ConformanceConfig,
    J: int,
) -> tuple[list[CheckResult], np.ndarray | None]:
    """Points checked on the real-time stream; also returns the pose the arm holds."""
    t_begin = time.monotonic()
    out, start = _reset_point(session, robot, rec, cmd, cfg, J)
    if start is None:
        return [*out, _ok("state_rate", False, "no JointState on robot/state")], None
    base = np.array(start.applied, dtype=float)
    target = base.copy()
    target[0] = np.clip(base[0] + cfg.move_rad, info.lower[0], info.upper[0])
    out += _stream_points(rec, cmd, cfg, J, base, target)
    out += _clamp_points(info, rec, cmd, J, target)
    out += _bad_command_points(rec, cmd, target, J)
    out.append(_watchdog_point(rec, cfg, J))
    out.append(_limits_point(info, rec, cfg, J, t_begin))
    return out, target


def _reset_point(
    session: zenoh.Session,
    robot: str,
    rec: StateRecorder,
    cmd: Commander,
    cfg: ConformanceConfig,
    J: int,
) -> tuple[list[CheckResult], JointState | None]:
    """robot/reset answers with the state at rest (else: the newest streamed state)."""
    try:
        start = request(
            session,
            keys.robot_reset(robot),
            cmd.signed(ResetRequest(0, time.time(), client=cmd.client)),
            JointState,
            cfg.query_timeout_s,
            {"J": J},
        )
        return [_ok("reset", True, f"at rest, tick {start.tick}")], start
    except (NoReply, RemoteError, DecodeError) as exc:
        return [_ok("reset", False, f"robot/reset: {exc}")], rec.latest(J)


def _stream_points(
    rec: StateRecorder,
    cmd: Commander,
    cfg: ConformanceConfig,
    J: int,
    base: np.ndarray,
    target: np.ndarray,
) -> list[CheckResult]:
    """State rate and command response: ramp joint 0 from `base` to `target`, then hold."""
    n = int(cfg.stream_s * cfg.rate_hz)
    frac = np.clip(np.arange(n) / (n / 3), 0.0, 1.0)  # a third ramping, the rest holding
    rows = base + np.outer(frac, target - base)
    t0 = time.monotonic()
    seqs = cmd.stream(rows)
    states = rec.since(t0, J)
    arrivals = np.array([t for t, _ in states])
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) if len(arrivals) > 2 else 0.0
    gaps = np.diff(arrivals) * 1e3 if len(arrivals) > 2 else np.zeros(1)
    rate_point = _ok(
        "state_rate",
        abs(rate - cfg.rate_hz) <= cfg.rate_tolerance * cfg.rate_hz,
        f"{rate:.1f} Hz over {len(arrivals)} samples (gap p50 {np.median(gaps):.1f} ms, "
        f"max {gaps.max():.1f} ms); expected {cfg.rate_hz:g} Hz ± "
        f"{cfg.rate_tolerance:.0%}",
        rate,
    )
    by_seq = dict(zip(seqs, rows, strict=True))
    applied = [(s, by_seq[s.command_seq]) for _, s in states if s.command_seq in by_seq]
    exact = all(np.allclose(s.applied, row, atol=1e-9) for s, row in applied if s.flags == 0)
    moved = (states[-1][1].position[0] - states[0][1].position[0]) if states else 0.0
    seen = len({s.command_seq for s, _ in applied}) / len(seqs)
    response_point = _ok(
        "command_response",
        seen >= 0.5 and exact and moved >= cfg.min_moved * cfg.move_rad,
        f"{seen:.0%} of {len(seqs)} commands applied "
        f"({'exactly' if exact else 'NOT as sent'}); joint 0 moved {moved * 1e3:.1f} mrad "
        f"of {cfg.move_rad * 1e3:.0f} commanded",
        moved,
    )
    return [rate_point, response_point, _numbering_point([st for _, st in states])]


RESET_OVERLAP = 5  # states from before a reset that may arrive after its reply


def _numbering_point(states: list[JointState]) -> CheckResult:
    """Published states count `seq` up by one and `tick` up with the robot's periods, so a
    client can tell a lost state (seq gap) from a missed tick (tick gap): docs/protocol.md.
    The stream starts right after a reset, which restarts the tick: a state published just
    before it may still arrive first (state and reply travel apart), so the window starts
    after a tick step back within its first RESET_OVERLAP states."""
    back = np.flatnonzero(np.diff([s.tick for s in states[: RESET_OVERLAP + 1]]) < 0)
    states = states[back[-1] + 1 :] if back.size else states
    d_seq = np.diff([s.seq for s in states])
    d_tick = np.diff([s.tick for s in states])
    bad = np.flatnonzero((d_seq < 1) | (d_tick < d_seq))
    increasing = bool(len(states) > 2 and not bad.size)
    lost, missed, _ = state_losses([(0.0, s) for s in states])
    where = ""
    if bad.size:
        a, b = states[bad[0]], states[bad[0] + 1]
        where = f" (first at seq {a.seq} -> {b.seq}, tick {a.tick} -> {b.tick}; {bad.size} such)"
    return _ok(
        "state_numbering",
        increasing and lost <= 0.01 * len(states),
        f"seq {'counts up' if increasing else 'does NOT count up'} over {len(states)} states "
        f"({lost} missing), tick gaps beyond them: {missed}{where}",
        float(lost),
    )


def _clamp_points(
    info: RobotInfo, rec: StateRecorder, cmd: Commander, J: int, target: np.ndarray
) -> list[CheckResult]:
    """Clamp and rate limit: one command past joint 0's upper limit, then back to target."""
    max_step = info.velocity_limit / info.rate_hz
    before = rec.latest(J)
    over = target.copy()
    over[0] = info.upper[0] + 0.5
    t_over = time.monotonic()
    s_over = cmd.send(over)
    got = rec.wait_applied(s_over, J, t_over, timeout=0.5)  # generous: loaded hosts stall
    cmd.stream(np.repeat(target[None], 10, axis=0))
    if got is None or before is None:
        return [
            _ok("clamp", False, "the over-limit command never showed as applied"),
            _ok("rate_limit", False, "the over-limit command never showed as applied"),
        ]
    step = np.abs(got.applied - before.applied)
    return [
        _ok(
            "clamp",
            bool(got.flags & FLAG_CLAMPED) and got.applied[0] <= info.upper[0],
            f"flags {got.flags}, applied[0] {got.applied[0]:.4f} <= upper {info.upper[0]:.4f}",
        ),
        _ok(
            "rate_limit",
            bool(got.flags & FLAG_RATE_LIMITED) and bool(np.all(step <= max_step * 1.01 + 1e-9)),
            f"setpoint moved {step.max():.4f} rad in one tick (limit "
            f"{max_step[np.argmax(step)]:.4f})",
        ),
    ]


def _watchdog_point(rec: StateRecorder, cfg: ConformanceConfig, J: int) -> CheckResult:
    """Stop commanding: the robot must hold its last setpoint and say so."""
    last = rec.latest(J)
    t_stop = time.monotonic()
    time.sleep(cfg.watchdog_wait_s)
    late = [s for t, s in rec.since(t_stop + cfg.watchdog_timeout_s + 0.1, J)]
    held = bool(late) and all(s.flags & FLAG_WATCHDOG_HOLD for s in late)
    still = last is not None and all(np.allclose(s.applied, last.applied, atol=1e-9) for s in late)
    return _ok(
        "watchdog",
        held and still,
        f"{len(late)} states after {cfg.watchdog_timeout_s:g} s without commands: "
        f"hold flag {'on' if held else 'MISSING'}, setpoint "
        f"{'held' if still else 'MOVED'}",
    )


def _limits_point(
    info: RobotInfo, rec: StateRecorder, cfg: ConformanceConfig, J: int, t_begin: float
) -> CheckResult:
    """No measured or applied position left the joint limits during the whole check."""
    every = [s for _, s in rec.since(t_begin, J)]
    q = np.array([s.position for s in every]) if every else np.zeros((0, J))
    a = np.array([s.applied for s in every]) if every else np.zeros((0, J))
    tol = cfg.limit_tolerance
    inside = bool(
        np.all(q >= info.lower - tol)
        and np.all(q <= info.upper + tol)
        and np.all(a >= info.lower)
        and np.all(a <= info.upper)
    )
    return _ok(
        "limits",
        inside and len(every) > 0,
        f"{len(every)} states inside limits"
        if inside
        else "a measured or applied position left the joint limits",
    )


def _bad_command_points(
    rec: StateRecorder, cmd: Commander, hold: np.ndarray, J: int
) -> list[CheckResult]:
    """Wrong length, NaN and garbage must never be applied; a stale seq is dropped+flagged."""
    t0 = time.monotonic()
    bad_seqs = []
    for position in (hold[:-1], np.full(J, np.nan)):
        cmd.seq += 1
        bad_seqs.append(cmd.seq)
        bad = JointCommand(seq=cmd.seq, stamp=time.time(), position=position, client=cmd.client)
        cmd.pub.put(encode(cmd.signed(bad)))
        cmd.stream(np.repeat(hold[None], 3, axis=0))
    cmd.pub.put(b"\x93not a flextrack message")
    cmd.stream(np.repeat(hold[None], 5, axis=0))
    states = rec.since(t0, J)
    applied_bad = [s.command_seq for _, s in states if s.command_seq in bad_seqs]
    alive = len(states) >= 3  # ~11 ticks of commands were sent; a loaded host may stall some
    out = [
        _ok(
            "bad_commands",
            not applied_bad and alive,
            "wrong-length, NaN and garbage commands were not applied; state kept flowing"
            if not applied_bad and alive
            else f"applied bad command seqs {applied_bad}"
            if applied_bad
            else "state stopped",
        )
    ]
    t1 = time.monotonic()
    good = cmd.send(hold)
    stale_pos = hold.copy()
    stale_pos[0] += 0.02
    stale = cmd.send(stale_pos, seq=good - 10)
    cmd.stream(np.repeat(hold[None], 5, axis=0))
    states = rec.since(t1, J)
    used = any(s.command_seq == stale for _, s in states)
    flagged = any(s.flags & FLAG_STALE_DROPPED for _, s in states)
    out.append(
        _ok(
            "stale_dropped",
            not used and flagged,
            f"stale seq {'APPLIED' if used else 'dropped'}, "
            f"FLAG_STALE_DROPPED {'set' if flagged else 'MISSING'}",
        )
    )
    return out


@dataclass(frozen=True)
class _FeedforwardPlan:
    """What the feedforward point streams: q_d(n), q_f(n) by index, q_f withheld on `late`."""

    q_d: np.ndarray  # (n_ticks, J) rad: joint 0 ramps by move_rad / 2 from the hold pose
    q_f: np.ndarray  # (n_ticks, J) rad: a feedforward that leads the reference a little
    gain: float = 0.3  # k of the law q_c(n) = q_f(n) - k (q - q_d(n - 1))
    delay: int = 3  # ticks the robot holds each index before playing it
    late: frozenset[int] = frozenset({30, 31})  # indices sent without q_f (baseline ticks)

    @property
    def n_ticks(self) -> int:
        return len(self.q_d)

    @staticmethod
    def around(hold: np.ndarray, move_rad: float, n_ticks: int = 60) -> _FeedforwardPlan:
        ramp = np.clip(np.arange(n_ticks) / 20.0, 0.0, 1.0)
        q_d = hold + np.outer(ramp, np.eye(len(hold))[0]) * move_rad / 2
        return _FeedforwardPlan(q_d=q_d, q_f=q_d + 0.2 * (q_d - hold))

    def law(self, n: int, q: np.ndarray, baseline: bool = False) -> np.ndarray:
        """The q_c(n) the robot must apply at measured q (q_d(n) in place of a withheld q_f,
        or of every q_f with `baseline`)."""
        q_f = self.q_d[n] if baseline or n in self.late else self.q_f[n]
        return q_f - self.gain * (q - self.q_d[n - 1])


def _stream_feedforward(
    plan: _FeedforwardPlan, rate_hz: float, cmd: Commander
) -> tuple[float, dict[int, float]]:
    """Send one FeedforwardCommand per index at `rate_hz` (RobotClient.send_feedforward);
    returns the monotonic time the stream began and the send time of each index."""
    sent: dict[int, float] = {}
    cmd.signed(None)  # the lease claimed before the stream's clock starts

    def work(n: int, _now: float) -> bool:
        if n >= plan.n_ticks:  # a stall longer than run_periodic's catch-up skipped past the end
            return True
        ff = None if n in plan.late else plan.q_f[n]
        sent[n] = time.monotonic()
        cmd.robot.send_feedforward(n, plan.q_d[n], ff, plan.gain, plan.delay)
        return n + 1 >= plan.n_ticks

    t0 = time.monotonic()
    run_periodic(work, 1.0 / rate_hz, lambda: False)
    time.sleep((plan.delay + 5) / rate_hz)  # the last indices are played `delay` later
    return t0, sent


def _law_violations(
    states: list[JointState], played: list[tuple[int, JointState]], plan: _FeedforwardPlan
) -> tuple[list[tuple[int, float, int]], int]:
    """(index, rad off the nearest lawful q_c, flags) of each index whose applied q_c breaks
    the law, and how many indices could be checked: those with their predecessor's state
    right before them (no state lost, no tick the robot missed: which q it had is unknown
    then) and no safety flag. A tick flagged late that the stream
    did not withhold arrived after its tick (a host stall): the robot must hold its setpoint
    or play the baseline law; the tick after it is not checked (its q_d(n - 1) never
    arrived)."""
    wrong, checked = [], 0
    for i, s in played:
        n = s.command_seq
        if n == 0 or i == 0 or s.flags & (FLAG_CLAMPED | FLAG_RATE_LIMITED):
            continue
        before = states[i - 1]
        if before.command_seq != n - 1 or before.tick != s.tick - 1 or _arrived_late(before, plan):
            continue
        candidates = (s.position, before.position)  # reads first / measures after
        expected = [plan.law(n, q) for q in candidates]
        if _arrived_late(s, plan):
            expected += [before.applied] + [plan.law(n, q, baseline=True) for q in candidates]
        off = min(float(np.abs(s.applied - q_c).max()) for q_c in expected)
        if off > 1e-9:
            wrong.append((n, off, s.flags))
        checked += 1
    return wrong, checked


def _wrong(wrong: list[tuple[int, float, int]]) -> str:
    return ", ".join(
        f"{n} ({off * 1e3:.3g} mrad off, flags {flags})" for n, off, flags in wrong[:4]
    )


def _arrived_late(state: JointState, plan: _FeedforwardPlan) -> bool:
    """Flagged late on an index the stream sent with its q_f (it reached the robot late)."""
    return bool(state.flags & FLAG_FEEDFORWARD_LATE) and state.command_seq not in plan.late


def _feedforward_point(
    session: zenoh.Session,
    robot: str,
    info: RobotInfo,
    rec: StateRecorder,
    cfg: ConformanceConfig,
    hold: np.ndarray,
    cmd: Commander,
) -> CheckResult:
    """Feedforward mode (optional): stream q_d(n) and q_f(n) by index, two indices without
    q_f; the robot must play every index `delay` ticks after it arrived, apply
    q_c(n) = q_f(n) - k (q - q_d(n - 1)) with its freshest q (the position of this state, or
    of the previous one for a robot that measures after stepping), and flag the two as
    baseline ticks."""
    if "feedforward" not in info.modes:
        return _ok("feedforward", True, "not offered (optional)")
    J, plan = len(hold), _FeedforwardPlan.around(hold, cfg.move_rad)
    n_ticks, delay, late = plan.n_ticks, plan.delay, plan.late
    t0, sent = _stream_feedforward(plan, cfg.rate_hz, cmd)
    states = [s for _, s in rec.since(t0, J)]
    arrivals = {s.command_seq: t for t, s in rec.since(t0, J) if 0 <= s.command_seq < n_ticks}
    played = [(i, s) for i, s in enumerate(states) if 0 <= s.command_seq < n_ticks]
    if len(played) < n_ticks // 2:
        return _ok("feedforward", False, f"only {len(played)} of {n_ticks} indices played")
    wrong, checked = _law_violations(states, played, plan)
    flagged = {s.command_seq for _, s in played if s.flags & FLAG_FEEDFORWARD_LATE}
    seen_late = late & {s.command_seq for _, s in played}
    lag = [(arrivals[n] - sent[n]) * cfg.rate_hz for n in arrivals if n in sent]
    lag_ticks = float(np.median(lag)) if lag else float("nan")
    passed = (
        not wrong
        and checked >= len(played) // 2  # a robot flagging most ticks late is not checked
        and seen_late <= flagged
        and len(flagged - late) <= 0.2 * len(played)
        and abs(lag_ticks - delay) <= 2.0
    )
    return _ok(
        "feedforward",
        passed,
        f"{len(played)} of {n_ticks} indices played {lag_ticks:.1f} ticks after sending "
        f"(delay {delay}); law {'exact' if not wrong else 'WRONG at ' + _wrong(wrong)} on "
        f"{checked}; baseline flags on {sorted(flagged)[:6]} (withheld q_f: {sorted(late)})",
        lag_ticks,
    )


def _lockstep_points(
    session: zenoh.Session,
    robot: str,
    info: RobotInfo,
    cfg: ConformanceConfig,
    hold: np.ndarray,
    commander: Commander,
) -> list[CheckResult]:
    """robot/step and robot/trajectory, if offered, commanding the pose the arm holds."""
    client = commander.client
    out = []
    J = len(hold)
    if "step" in info.modes:
        try:
            bad = JointCommand(seq=1, stamp=time.time(), position=np.zeros(J + 1), client=client)
            bad = commander.signed(bad)
            request(session, keys.robot_step(robot), bad, JointState, cfg.query_timeout_s)
            refused = "ACCEPTED a wrong-length step"
        except RemoteError as exc:
            refused = f"wrong length refused ({exc.code})"
        except NoReply:
            refused = "no reply to a wrong-length step"
        try:
            cmd = commander.signed(
                JointCommand(seq=2, stamp=time.time(), position=hold, client=client)
            )
            s = request(
                session, keys.robot_step(robot), cmd, JointState, cfg.query_timeout_s, {"J": J}
            )
            out.append(_ok("step", "refused" in refused, f"one tick -> tick {s.tick}; {refused}"))
        except (NoReply, RemoteError, DecodeError) as exc:
            out.append(_ok("step", False, f"robot/step: {exc}"))
    else:
        out.append(_ok("step", True, "not offered (optional)"))
    if "trajectory" in info.modes:
        n = 20
        rows = np.repeat(hold[None], n, axis=0)
        req = TrajectoryRequest(seq=3, stamp=time.time(), command=rows, start=hold, client=client)
        req = commander.signed(req)
        try:
            r = request(
                session,
                keys.robot_trajectory(robot),
                req,
                TrajectoryResponse,
                cfg.query_timeout_s,
                {"J": J, "N": n},
            )
            out.append(_ok("trajectory", r.position.shape == (n, J), f"{n} x {J} response"))
        except (NoReply, RemoteError, DecodeError) as exc:
            out.append(_ok("trajectory", False, f"robot/trajectory: {exc}"))
    else:
        out.append(_ok("trajectory", True, "not offered (optional)"))
    return out


def _pose_point(
    session: zenoh.Session, robot: str, info: RobotInfo, cfg: ConformanceConfig, cmd: Commander
) -> CheckResult:
    """The pose policy: a reset pose outside the limits is refused (bad_request), not
    clamped and moved to (an accepted reset replies only once the arm is there)."""
    pose = (info.lower + info.upper) / 2
    pose[0] = info.upper[0] + 0.1
    what = f"reset pose {pose[0]:.3f} > upper {info.upper[0]:.3f} on {info.joint_names[0]}"
    try:
        reset = cmd.signed(ResetRequest(0, time.time(), position=pose, client=cmd.client))
        request(session, keys.robot_reset(robot), reset, JointState, cfg.query_timeout_s)
        return _ok("pose_policy", False, f"{what}: ACCEPTED (clamped?)")
    except RemoteError as exc:
        return _ok("pose_policy", exc.code == "bad_request",
                   f"{what}: refused ({exc.code}: {exc.message[:80]})")  # fmt: skip
    except NoReply:
        return _ok("pose_policy", False, f"{what}: no reply")


def _fault_point(
    session: zenoh.Session, robot: str, info: RobotInfo, rec: StateRecorder,
    cfg: ConformanceConfig,
) -> CheckResult:  # fmt: skip
    """A healthy endpoint reports no fault: robot/info parameters["fault"] empty and no
    state flagged FLAG_FAULT during the check (a faulted robot fails with its reason)."""
    try:
        now_info = request(
            session, keys.robot_info(robot), InfoRequest(), RobotInfo, cfg.query_timeout_s
        )
    except (NoReply, RemoteError, DecodeError) as exc:
        return _ok("fault", False, f"robot/info: {exc}")
    if "fault" not in now_info.parameters:
        return _ok("fault", False, "robot/info parameters have no 'fault' (the contract's)")
    reason = now_info.parameters["fault"]
    faulted = sum(bool(s.flags & FLAG_FAULT) for _, s in rec.since(0.0, len(info.joint_names)))
    detail = f"faulted: {reason}" if reason else f"no fault reported; {faulted} states flagged"
    return _ok("fault", not reason and faulted == 0, detail)


def _lease_point(
    session: zenoh.Session,
    robot: str,
    rec: StateRecorder,
    first: Commander,
    second: Commander,
    hold: np.ndarray,
    cfg: ConformanceConfig,
) -> CheckResult:
    """One commander at a time: while `first` streams `hold`, `second` commands a pose
    `move_rad` away and asks for a reset; neither may take effect, the states must name
    `first` as commander and flag the refusal. Then `first` leaves (token undeclared) and
    `second` must be accepted. Leaves `second` holding the lease."""
    J = len(hold)
    other = hold.copy()
    other[0] = hold[0] - cfg.move_rad if hold[0] - cfg.move_rad > -np.pi else hold[0] + cfg.move_rad
    t0 = time.monotonic()
    for k in range(20):  # interleaved at 100 Hz: the holder keeps its lease alive
        first.send(hold)
        second.send(other)
        # a spoofer: the holder's public id (it is in every state) without its lease token
        spoof = JointCommand(seq=first.seq + 1000 + k, stamp=time.time(), position=other,
                             client=first.client)  # fmt: skip
        second.pub.put(encode(spoof))
        time.sleep(first.period)
    try:
        reset = ResetRequest(0, time.time(), position=other, client=second.client)
        request(session, keys.robot_reset(robot), reset, JointState, cfg.query_timeout_s)
        reset_refused = "a second client's reset was ACCEPTED"
    except RemoteError as exc:
        reset_refused = f"second client's reset refused ({exc.code})" if exc.code == "busy" else ""
    except NoReply:
        reset_refused = ""
    during = [s for _, s in rec.since(t0, J)]
    named = bool(during) and all(s.commander == first.client for s in during)
    flagged = any(s.flags & FLAG_NOT_COMMANDER for s in during)
    obeyed = any(np.allclose(s.applied, other, atol=1e-9) for s in during)
    first.close()  # leaves: its token goes, the lease must be free at once
    t1 = time.monotonic()
    second.stream(np.repeat(other[None], int(0.5 * cfg.rate_hz), axis=0))
    after = [s for _, s in rec.since(t1, J)]
    taken = [t - t1 for t, s in rec.since(t1, J) if s.commander == second.client]
    moved = any(s.commander == second.client and s.command_seq > 0 for s in after)
    passed = named and flagged and not obeyed and "refused" in reset_refused and bool(taken)
    detail = (
        f"while {first.client} held it: states name {'it' if named else 'SOMEONE ELSE'}, "
        f"FLAG_NOT_COMMANDER {'set' if flagged else 'MISSING'}, second client's commands and "
        f"unsigned ones under its id {'APPLIED' if obeyed else 'refused'}, "
        f"{reset_refused or 'reset: no busy refusal'}; "
        + (
            f"after it left: second client commanding {taken[0] * 1e3:.0f} ms later"
            + ("" if moved else " (no command applied)")
            if taken
            else "after it left: second client NOT accepted within 0.5 s"
        )
    )
    return _ok("lease", passed, detail, taken[0] if taken else None)


def _halt_on_close_point(
    rec: StateRecorder, cmd: Commander, hold: np.ndarray, cfg: ConformanceConfig
) -> CheckResult:
    """A client that closes mid-stream (its token goes, no last command): the lease is free
    at once, and after the watchdog timeout the arm holds where the stream left it (every
    state FLAG_WATCHDOG_HOLD, the setpoint still), never driven anywhere else."""
    J = len(hold)
    start = rec.latest(J)
    if start is None:
        return _ok("halt_on_close", False, "no JointState on robot/state")
    goal = start.applied.copy()
    goal[0] = hold[0]  # back toward the pose the check holds: a small move
    rows = start.applied + np.outer(np.linspace(0.0, 1.0, int(0.3 * cfg.rate_hz)),
                                    goal - start.applied)  # fmt: skip
    cmd.stream(rows)  # moving when it closes
    last_before = rec.latest(J)
    t_close = time.monotonic()
    cmd.close()
    time.sleep(cfg.watchdog_timeout_s + 0.5)
    after = rec.since(t_close, J)
    freed = [t - t_close for t, s in after if s.commander == ""]
    late = [s for t, s in after if t >= t_close + cfg.watchdog_timeout_s + 0.1]
    held = bool(late) and all(s.flags & FLAG_WATCHDOG_HOLD for s in late)
    still = bool(late) and all(np.allclose(s.applied, late[0].applied, atol=1e-9) for s in late)
    max_step = float(np.max(np.abs(goal - start.applied))) + 1e-6
    where = (
        last_before is not None
        and bool(late)
        and (float(np.max(np.abs(late[0].applied - last_before.applied))) <= max_step)
    )
    passed = bool(freed) and freed[0] < 0.5 and held and still and where
    return _ok(
        "halt_on_close",
        passed,
        (f"lease free {freed[0] * 1e3:.0f} ms after the client closed" if freed
         else "lease NOT freed after the client closed")
        + f"; {len(late)} states later: hold flag {'on' if held else 'MISSING'}, setpoint "
        + ("held" if still else "MOVED")
        + (" where the stream left it" if where else " NOT where the stream left it"),
        freed[0] if freed else None,
    )  # fmt: skip


def _first_fault(
    rec: StateRecorder, J: int, t0: float, present: bool, timeout: float
) -> tuple[float, JointState] | None:
    """The first state since `t0` whose FLAG_FAULT is `present` (arrival, state), or None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for t, s in rec.since(t0, J):
            if bool(s.flags & FLAG_FAULT) == present:
                return t, s
        time.sleep(0.02)
    return None


def _refused_for_fault(
    session: zenoh.Session, robot: str, cmd: Commander, pose: np.ndarray, cfg: ConformanceConfig
) -> str:
    """ "" if a reset to `pose` is refused with code "fault" and a reason, else what happened."""
    try:
        reset = cmd.signed(ResetRequest(0, time.time(), position=pose, client=cmd.client))
        request(session, keys.robot_reset(robot), reset, JointState, cfg.query_timeout_s)
        return "a reset was ACCEPTED"
    except RemoteError as exc:
        return "" if exc.code == "fault" and exc.message else f"reset refused {exc.code}"
    except NoReply:
        return "no reply to a reset"


def _fault_reason(session: zenoh.Session, robot: str, cfg: ConformanceConfig) -> str:
    try:
        info = request(session, keys.robot_info(robot), InfoRequest(), RobotInfo,
                       cfg.query_timeout_s)  # fmt: skip
    except (NoReply, RemoteError, DecodeError):
        return ""
    return str(info.parameters.get("fault", ""))


def _drill_points(
    session: zenoh.Session, robot: str, info: RobotInfo, rec: StateRecorder, cmd: Commander,
    cfg: ConformanceConfig, drill: Drill | None,
) -> list[CheckResult]:  # fmt: skip
    """The points that need the robot to fail on request: stale first (it clears), then the
    e-stop (a fault the endpoint may latch until it restarts)."""
    J = len(info.joint_names)
    return [_stale_point(session, robot, rec, cmd, cfg, drill, J),
            _estop_point(session, robot, info, rec, cmd, cfg, drill)]  # fmt: skip


NOT_DRILLED = "not drilled (flextrack check-robot --drill asks you to make the robot fail)"


def _stale_point(
    session: zenoh.Session, robot: str, rec: StateRecorder, cmd: Commander,
    cfg: ConformanceConfig, drill: Drill | None, J: int,
) -> CheckResult:  # fmt: skip
    """Drill "stale": the robot's state stops (a paused driver, a pulled cable). The endpoint
    must fault within `stale_bound_s` of the last fresh state, keep publishing (flagged),
    refuse commands with the reason, and clear once the state flows again ("resume")."""
    if drill is None:
        return CheckResult("stale", True, NOT_DRILLED, ran=False)
    t0 = time.monotonic()
    drill("stale")
    got = _first_fault(rec, J, t0, True, cfg.drill_wait_s)
    if got is None:
        drill("resume")
        return _ok("stale", False, f"no state flagged FLAG_FAULT within {cfg.drill_wait_s:g} s")
    t_fault, faulted = got
    fresh = [t for t, s in rec.since(t0 - 1.0, J) if t < t_fault
             and not s.flags & (FLAG_STALE_STATE | FLAG_FAULT)]  # fmt: skip
    seen_s = t_fault - fresh[-1] if fresh else float("nan")
    reason = _fault_reason(session, robot, cfg)
    refusal = _refused_for_fault(session, robot, cmd, faulted.applied, cfg)
    t1 = time.monotonic()
    time.sleep(0.5)
    published = len(rec.since(t1, J))
    t2 = time.monotonic()
    drill("resume")
    back = _first_fault(rec, J, t2, False, cfg.drill_wait_s)
    passed = seen_s <= cfg.stale_bound_s and bool(reason) and not refusal and published >= 1
    passed = passed and back is not None
    return _ok(
        "stale",
        passed,
        f"faulted {seen_s:.2f} s after the last fresh state (bound {cfg.stale_bound_s:g} s): "
        f"{reason or 'NO reason in robot/info'}; {published} states in 0.5 s; "
        f"{refusal or 'reset refused (fault)'}; "
        + (f"cleared {back[0] - t2:.2f} s after the state flowed again" if back
           else f"NOT cleared {cfg.drill_wait_s:g} s after the state flowed again"),
        seen_s,
    )  # fmt: skip


def _estop_point(
    session: zenoh.Session, robot: str, info: RobotInfo, rec: StateRecorder, cmd: Commander,
    cfg: ConformanceConfig, drill: Drill | None,
) -> CheckResult:  # fmt: skip
    """Drill "estop": while e-stopped every state flags FLAG_FAULT and a hold, a reset is
    refused with code "fault" and the reason, streamed commands are not applied; after
    "release" (released and re-enabled) the endpoint holds where the arm is (no drive back
    to an old setpoint), or stays faulted until it restarts (a latched fault, said so)."""
    if drill is None:
        return CheckResult("estop", True, NOT_DRILLED, ran=False)
    J = len(info.joint_names)
    t0 = time.monotonic()
    drill("estop")
    got = _first_fault(rec, J, t0, True, cfg.drill_wait_s)
    if got is None:
        return _ok("estop", False, f"no state flagged FLAG_FAULT within {cfg.drill_wait_s:g} s")
    reason = _fault_reason(session, robot, cfg)
    refusal = _refused_for_fault(session, robot, cmd, got[1].applied, cfg)
    target = got[1].applied.copy()
    target[0] = np.clip(target[0] + cfg.move_rad, info.lower[0], info.upper[0])
    t1 = time.monotonic()
    seqs = set(cmd.stream(np.repeat(target[None], int(0.3 * cfg.rate_hz), axis=0)))
    during = [s for _, s in rec.since(t1, J)]
    obeyed = any(s.command_seq in seqs for s in during)
    holding = bool(during) and all(s.flags & FLAG_FAULT and s.flags & FLAG_WATCHDOG_HOLD
                                   for s in during)  # fmt: skip
    t2 = time.monotonic()
    drill("release")
    back = _first_fault(rec, J, t2, False, cfg.drill_wait_s)
    jump = float(np.max(np.abs(back[1].applied - back[1].position))) if back else 0.0
    after = (f"cleared {back[0] - t2:.1f} s after the release, holding {jump:.3f} rad from the "
             "measured pose" if back else "still faulted after the release (latched: restart "
             "the endpoint)")  # fmt: skip
    passed = bool(reason) and not refusal and not obeyed and holding and jump < 0.05
    return _ok(
        "estop",
        passed,
        f"{reason or 'NO reason in robot/info'}; {refusal or 'reset refused (fault)'}; "
        f"streamed commands {'APPLIED' if obeyed else 'not applied'}; {len(during)} states "
        f"{'faulted and holding' if holding else 'NOT all faulted and holding'}; {after}",
    )


def results_json(results: list[CheckResult]) -> dict:
    return {"passed": all(r.passed for r in results), "checks": [asdict(r) for r in results]}
