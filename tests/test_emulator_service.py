"""The emulator service: its transport-free core, then the real process over Zenoh."""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.robot_emulator.config import EmulatorConfig, plant_config
from services.robot_emulator.sea_arm import SeaArm
from services.robot_emulator.service import EmulatorCore
from shared import keys
from shared.codec import decode, encode
from shared.feedforward_mode import feedback_command
from shared.messages import (
    FLAG_CLAMPED,
    FLAG_FEEDFORWARD_LATE,
    FLAG_FEEDFORWARD_LINEAR,
    FLAG_NOT_COMMANDER,
    FLAG_RATE_LIMITED,
    FLAG_STALE_DROPPED,
    FLAG_STOPPED,
    FLAG_WATCHDOG_HOLD,
    ErrorReply,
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
)
from shared.motion import slow_path
from shared.robot_description import load_arm
from shared.transport import (
    RemoteError,
    RequestRejected,
    ZenohSettings,
    declare_commander,
    open_session,
    request,
    wait_for_service,
)

ARM = load_arm()
REPO = Path(__file__).resolve().parents[1]


CLIENT = "test-client"


def cmd(seq: int, q: np.ndarray, client: str = CLIENT) -> JointCommand:
    return JointCommand(
        seq=seq, stamp=time.time(), position=np.asarray(q, dtype=float), client=client
    )


# --- core, no transport --------------------------------------------------------------------


@pytest.fixture(scope="module")
def core():
    with SeaArm(EmulatorConfig(seed=3)) as sim:
        yield EmulatorCore(sim)


def test_core_trajectory_equals_filtered_sim_run(core):
    """Row i of the response is SeaArm's measurement after the filtered row i."""
    q_c = np.tile(ARM.home, (120, 1))
    q_c[20:, 3] += 0.3  # a jump: rate limited over several rows
    resp = core.trajectory(TrajectoryRequest(seq=1, stamp=0.0, client=CLIENT, command=q_c))
    assert resp.position.shape == (120, 7) and resp.flags.shape == (120,)
    assert resp.flags[20] & FLAG_RATE_LIMITED and not resp.flags[0]
    with SeaArm(core.config) as twin:
        # the same history of runs as the core's sim: every reset starts a new run (friction
        # drift, loop phases), so the twin resets as often (core init + the request's reset)
        for _ in range(2):
            twin.reset(ARM.home)
        Q, QD = twin.run(resp.applied)
    assert np.array_equal(Q, resp.position) and np.array_equal(QD, resp.velocity)
    assert core.mode == "lockstep"


def test_core_modes_switch(core):
    core.step(cmd(1_000, ARM.home))
    assert core.mode == "lockstep"
    assert core.realtime_tick() is None  # the wall clock does not move the arm
    core.command(cmd(1_001, ARM.home))
    assert core.mode == "realtime"
    assert isinstance(core.realtime_tick(), JointState)
    core.reset(ResetRequest(seq=1, stamp=0.0, client=CLIENT))
    assert core.mode == "lockstep" and core.realtime_tick() is None


def test_core_step_sessions_restart_seq_after_a_pause():
    with SeaArm(EmulatorConfig(watchdog_timeout_s=0.05)) as sim:
        core = EmulatorCore(sim)
        assert core.step(cmd(50, ARM.home)).command_seq == 50
        stale = core.step(cmd(3, ARM.home))
        assert stale.flags & FLAG_STALE_DROPPED and stale.command_seq == 50
        time.sleep(0.1)  # longer than the timeout: a new client may start over
        fresh = core.step(cmd(1, ARM.home))
        assert not fresh.flags & FLAG_STALE_DROPPED and fresh.command_seq == 1


def test_core_stop_holds_the_measured_pose_ahead_of_the_reference():
    """A StopCommand holds the q measured at the tick before (FLAG_STOPPED) while the buffered
    reference keeps moving; a resume plays it again `delay` ticks later; lockstep ignores it."""
    with SeaArm(EmulatorConfig(seed=2)) as sim:
        core = EmulatorCore(sim)
        core.reset(ResetRequest(seq=1, stamp=0.0, client=CLIENT))
        core.stop(StopCommand(seq=1, stamp=0.0, source="kbd"))  # lockstep, no stream: nothing
        delay, states = 3, []
        for n in range(40):
            q_d = ARM.home + 0.002 * n
            core.feedforward(FeedforwardCommand(
                seq=n, stamp=0.0, index=n, desired=q_d, feedforward=q_d, gain=0.4,
                delay=delay, client=CLIENT, source="kbd",
            ))  # fmt: skip
            if n in (10, 20):
                core.stop(StopCommand(seq=n, stamp=0.0, hold=n == 10, source="kbd"))
            states.append(core.realtime_tick())
        held = [i for i, s in enumerate(states) if s.flags & FLAG_STOPPED]
        assert held == list(range(10, 20 + delay))
        for i in held[1:]:  # the first step back may be rate limited (the safety filter)
            np.testing.assert_array_equal(states[i].applied, states[9].position)
        assert states[20 + delay].command_seq == 20 + delay - delay
        assert core.info(InfoRequest()).parameters["feedforward_stops"] == 1


def test_core_feedforward_mode_runs_the_law_at_its_tick():
    """Feedforward commands are played by index `delay` ticks after q_d(n) arrived, with
    q_c = q_f(n) - k (q - q_d(n - 1)) from the previous tick's measurement; a missing q_f(n)
    is a flagged baseline tick; a silent stream ends in the watchdog hold."""
    with SeaArm(EmulatorConfig(seed=1)) as sim:
        core = EmulatorCore(sim)
        core.reset(ResetRequest(seq=1, stamp=0.0, client=CLIENT))
        t = np.arange(12) / 100.0
        q_d = ARM.home + 0.02 * np.sin(2 * np.pi * t)[:, None]
        q_f = q_d + 0.004
        k, delay = 0.4, 2
        for n in range(len(q_d)):
            ff = None if n == 5 else q_f[n]
            msg = FeedforwardCommand(
                seq=n,
                stamp=0.0,
                index=n,
                desired=q_d[n],
                feedforward=ff,
                gain=k,
                delay=delay,
                client=CLIENT,
            )
            core.feedforward(msg)
        assert core.mode == "realtime"
        states = [core.realtime_tick() for _ in range(len(q_d) + delay)]
        assert [s.command_seq for s in states[:delay]] == [-1] * delay  # the playout delay
        played = states[delay:]
        assert [s.command_seq for s in played] == list(range(len(q_d)))
        for n in range(1, len(q_d)):
            q_prev = states[delay + n - 1].position  # measured one tick before n is applied
            feedforward = q_d[n] if n == 5 else q_f[n]
            np.testing.assert_allclose(
                played[n].applied, feedback_command(feedforward, q_prev, q_d[n - 1], k)
            )
            assert bool(played[n].flags & FLAG_FEEDFORWARD_LATE) == (n == 5)
        time.sleep(core.config.watchdog_timeout_s + 0.05)
        assert core.realtime_tick().flags & FLAG_WATCHDOG_HOLD
        params = core.info(InfoRequest()).parameters
        assert (params["feedforward_played"], params["feedforward_late"]) == (11, 1)
        restart = FeedforwardCommand(  # an older index after the hold: a new stream
            seq=99,
            stamp=0.0,
            index=0,
            desired=q_d[0],
            feedforward=q_f[0],
            gain=k,
            delay=0,
            client=CLIENT,
        )
        core.feedforward(restart)
        assert core.realtime_tick().command_seq == 0


def _filter(client: str = CLIENT, **change) -> FeedforwardFilter:
    """A FIR over 3 samples that adds 0.01 rad: q_f = q_d(n) + 0.01 (taps at the centre)."""
    taps = np.zeros((7, 3, 7))
    taps[:, 1, :] = np.eye(7)
    fields = {"taps": taps, "bias": ARM.home + 0.01, "in_mean": ARM.home, "anchor": 1} | change
    return FeedforwardFilter(seq=1, stamp=0.0, client=client, **fields)


def test_core_plays_its_linear_filter_when_the_learned_q_f_is_late():
    """With a FeedforwardFilter set, index 3's missing q_f is the filter's (flagged late and
    linear), counted per level; a malformed filter is refused and changes nothing."""
    with SeaArm(EmulatorConfig(seed=1)) as sim:
        core = EmulatorCore(sim)
        core.reset(ResetRequest(seq=1, stamp=0.0, client=CLIENT))
        core.feedforward_filter(_filter())
        with pytest.raises(RequestRejected, match="anchor"):
            core.feedforward_filter(_filter(anchor=3))
        q_d = ARM.home + 0.001 * np.arange(8)[:, None]
        for n in range(len(q_d)):
            core.feedforward(FeedforwardCommand(
                seq=n, stamp=0.0, index=n, desired=q_d[n],
                feedforward=None if n == 3 else q_d[n] + 0.002, gain=0.0, client=CLIENT,
            ))  # fmt: skip
        states = [core.realtime_tick() for _ in range(len(q_d))]
        late = [s.command_seq for s in states if s.flags & FLAG_FEEDFORWARD_LATE]
        assert late == [3] and states[3].flags & FLAG_FEEDFORWARD_LINEAR
        np.testing.assert_allclose(states[3].applied, q_d[3] + 0.01)  # k = 0: q_c = q_f
        params = core.info(InfoRequest()).parameters
        assert (params["feedforward_linear"], params["feedforward_late"]) == (1, 1)


def test_core_rejects_bad_requests(core):
    with pytest.raises(RequestRejected, match="outside the joint limits"):
        core.reset(ResetRequest(seq=1, stamp=0.0, client=CLIENT, position=ARM.upper + 0.2))
    with pytest.raises(RequestRejected, match="reset=True"):
        core.trajectory(
            TrajectoryRequest(
                seq=1, stamp=0.0, command=np.zeros((3, 7)), start=ARM.home, reset=False
            )
        )
    with pytest.raises(RequestRejected, match="rows"):
        core.trajectory(
            TrajectoryRequest(seq=1, stamp=0.0, client=CLIENT, command=np.zeros((0, 7)))
        )


def test_core_long_trajectory_is_bounded_and_others_are_told_busy(core, monkeypatch):
    """A trajectory holds the arm at most REQUEST_BUDGET_S; meanwhile a step or reset is told
    "busy" within ~BUSY_WAIT_S, info answers at once, and over-long requests are refused."""
    from services.robot_emulator import service

    with pytest.raises(RequestRejected, match=r"1\.\.10000 rows"):
        core.trajectory(TrajectoryRequest(1, 0.0, np.tile(ARM.home, (10_001, 1)), client=CLIENT))
    monkeypatch.setattr(service, "REQUEST_BUDGET_S", 0.3)  # whatever the length
    errors: list[RequestRejected] = []

    def long_run() -> None:
        try:
            core.trajectory(
                TrajectoryRequest(1, 0.0, np.tile(ARM.home, (10_000, 1)), client=CLIENT)
            )
        except RequestRejected as exc:
            errors.append(exc)

    t = threading.Thread(target=long_run)
    t0 = time.monotonic()
    t.start()
    time.sleep(0.1)
    asked = time.monotonic()
    with pytest.raises(RequestRejected, match="busy: a 10000-row trajectory has held") as busy:
        core.step(cmd(1, ARM.home))
    # (bounds loose for a loaded host: BUSY_WAIT_S is 0.1 s; the trajectory alone takes seconds)
    assert busy.value.code == "busy" and time.monotonic() - asked < 1.0
    asked = time.monotonic()
    assert core.info(InfoRequest(1, 0.0)).robot_id == core.config.robot_id
    assert time.monotonic() - asked < 0.5
    t.join(10)
    assert time.monotonic() - t0 < 0.3 + 2.0  # stopped at its budget, not after 10,000 rows
    assert errors and errors[0].code == "time_budget" and "of 10000 rows" in str(errors[0])
    assert core.reset(ResetRequest(1, 0.0, client=CLIENT)).position.shape == (
        7,
    )  # the arm is free again


def test_core_info_reports_every_parameter(core):
    info = core.info(InfoRequest())
    assert info.kind == "emulator" and info.fingerprint == ARM.fingerprint()
    for name in ("spring_stiffness", "link_viscous_friction", "rotor_inertia", "servo_kp"):
        assert len(info.parameters[name]) == 7
    assert info.parameters["spring_stiffness"][0] == 843.0
    assert decode(encode(info), RobotInfo).parameters == info.parameters


# --- the real process over loopback Zenoh --------------------------------------------------

ROBOT = "emutest"


@pytest.fixture(scope="module")
def live(module_router):
    endpoint = module_router.endpoint
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.robot_emulator", "--robot", ROBOT, "--instance", "t",
         "--connect", endpoint, "--watchdog", "0.2", "--seed", "1", "--log-level", "WARNING"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    session = None
    try:
        session = open_session(ZenohSettings(connect=(endpoint,)))
        wait_for_service(session, "robot_emulator", ROBOT, timeout=60)
        yield session, proc
    finally:
        if session is not None:
            session.close()
        proc.terminate()
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
    assert rc == 0, proc.stdout.read().decode(errors="replace")[-2000:]


def assert_alive(session) -> None:
    info = request(session, keys.robot_info(ROBOT), InfoRequest(), RobotInfo, timeout=10)
    assert info.robot_id == ROBOT
    assert wait_for_service(session, "robot_emulator", ROBOT, timeout=5)


def raw_query(session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=10))
    assert len(replies) == 1 and replies[0].err is not None
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


@pytest.mark.integration
def test_info(live):
    session, _ = live
    info = request(session, keys.robot_info(ROBOT), InfoRequest(), RobotInfo, dims={"J": 7})
    assert info.joint_names == list(ARM.joint_names)
    assert info.fingerprint == ARM.fingerprint()
    assert set(info.modes) == {"realtime", "step", "trajectory", "feedforward"}
    np.testing.assert_array_equal(info.lower, ARM.lower)
    assert info.rate_hz == 100.0 and info.parameters["watchdog_timeout_s"] == 0.2


@pytest.mark.integration
def test_feedforward_filter_over_zenoh(live):
    """Set over its queryable (RobotInfo back); a malformed one is one clear ErrorReply and
    the endpoint keeps serving."""
    session, _ = live
    key = keys.robot_feedforward_filter(ROBOT)
    info = request(session, key, _filter(), RobotInfo)
    assert info.robot_id == ROBOT
    err = raw_query(session, key, encode(_filter(anchor=3)))
    assert "feedforward filter: anchor" in err.message and "\n" not in err.message
    for bad in (_filter(taps=np.full((7, 3, 7), np.nan)), _filter(taps=np.zeros((8, 3, 8)))):
        assert raw_query(session, key, encode(bad)).code == "decode_error"  # NaN; 8 joints
    cleared = request(session, key, FeedforwardFilter(seq=2, stamp=0.0, client=CLIENT), RobotInfo)
    assert cleared.robot_id == ROBOT
    assert_alive(session)


@pytest.mark.integration
def test_reset_and_lockstep_step(live):
    session, _ = live
    pose = ARM.home + 0.05
    rest = request(
        session,
        keys.robot_reset(ROBOT),
        ResetRequest(seq=1, stamp=0.0, client=CLIENT, position=pose),
        JointState,
    )
    assert rest.tick == 0 and np.max(np.abs(rest.position - pose)) < 0.1
    ticks = []
    for seq in range(1, 6):
        st = request(session, keys.robot_step(ROBOT), cmd(seq, pose), JointState)
        ticks.append(st.tick)
        assert st.command_seq == seq and st.flags == 0
    assert ticks == [1, 2, 3, 4, 5]  # one tick per step: nothing else moves the arm
    # Out of limits: clamped and flagged, never applied beyond the limits.
    st = request(session, keys.robot_step(ROBOT), cmd(6, ARM.upper + 1.0), JointState)
    assert st.flags & FLAG_CLAMPED and np.all(st.applied <= ARM.upper)
    # Stale sequence number: dropped, flagged, the arm keeps its previous setpoint.
    stale = request(session, keys.robot_step(ROBOT), cmd(2, ARM.lower), JointState)
    assert stale.flags & FLAG_STALE_DROPPED and stale.command_seq == 6
    with pytest.raises(RemoteError, match="outside the joint limits"):
        request(
            session, keys.robot_reset(ROBOT),
            ResetRequest(seq=2, stamp=0.0, client=CLIENT, position=ARM.lower - 1.0), JointState,
        )  # fmt: skip
    assert_alive(session)


@pytest.mark.integration
def test_lockstep_trajectory_repeats_and_is_filtered(live):
    session, _ = live
    q_c = np.tile(ARM.home, (300, 1))
    q_c[:, 3] += 0.3 * np.sin(np.linspace(0, 2 * np.pi, 300))
    q_c[250:, 1] = ARM.upper[1] + 0.5  # beyond the limit at the end
    req = TrajectoryRequest(
        seq=1, stamp=0.0, client=CLIENT, command=q_c, start=ARM.home, reset=True
    )
    a = request(session, keys.robot_trajectory(ROBOT), req, TrajectoryResponse, timeout=60)
    b = request(session, keys.robot_trajectory(ROBOT), req, TrajectoryResponse, timeout=60)
    assert a.position.shape == (300, 7)
    # The default (baxter) plant: a repeat after a reset is a slightly different run
    # (friction drift, loop phases, and a start transient that depends on where the last
    # run left the arm: the reset moves there like the real arm), the same command gives
    # (here the first run ends pushing S1 past its limit, so the integral the second starts
    # with has wound up), the same command gives the same run within a few hundredths.
    assert not np.array_equal(a.position, b.position)
    assert np.abs(a.position - b.position).max() < 0.06
    assert np.all(a.flags[250:] & FLAG_CLAMPED) and not np.any(a.flags[:250] & FLAG_CLAMPED)
    assert np.all(a.applied <= ARM.upper) and np.all(a.position <= ARM.upper)
    assert a.sim_seconds > 0
    # Continuing without reset starts where the last request ended.
    more = TrajectoryRequest(seq=2, stamp=0.0, client=CLIENT, command=q_c[-5:], reset=False)
    c = request(session, keys.robot_trajectory(ROBOT), more, TrajectoryResponse, timeout=60)
    assert np.max(np.abs(c.position[0] - a.position[-1])) < 0.05


@pytest.mark.integration
def test_realtime_stream_stale_and_watchdog(live):
    session, _ = live
    request(
        session, keys.robot_reset(ROBOT), ResetRequest(seq=3, stamp=0.0, client=CLIENT), JointState
    )
    states: list[JointState] = []
    lock = threading.Lock()

    def on_state(sample) -> None:  # callback only stores; decoding happens below
        with lock:
            states.append(sample.payload.to_bytes())

    sub = session.declare_subscriber(keys.robot_state(ROBOT), on_state)
    pub = session.declare_publisher(keys.robot_command(ROBOT))
    try:
        target = ARM.home.copy()
        target[3] += 0.1
        for seq in range(1, 31):
            pub.put(encode(cmd(seq, target)))
            time.sleep(0.01)
        pub.put(encode(cmd(10, ARM.lower)))  # stale
        pub.put(b"\x93not a message")  # malformed: dropped with a log line
        for seq in range(31, 41):
            pub.put(encode(cmd(seq, target)))
            time.sleep(0.01)
        time.sleep(0.6)  # no commands: the watchdog must hold
    finally:
        sub.undeclare()
        pub.undeclare()
    with lock:
        decoded = [decode(raw, JointState, {"J": 7}) for raw in states]
    assert len(decoded) > 10
    assert all(b.tick > a.tick for a, b in itertools.pairwise(decoded))
    seqs = [s.command_seq for s in decoded]
    after_stale = seqs[int(np.argmax(np.array(seqs) >= 30)) :]
    assert max(seqs) == 40 and 10 not in after_stale  # the stale command was never applied
    assert any(s.flags & FLAG_STALE_DROPPED for s in decoded)
    streaming = [s for s in decoded if s.command_seq == 40]
    np.testing.assert_allclose(streaming[0].applied, target, atol=1e-9)  # 0.1 rad < rate limit
    tail = decoded[-5:]
    assert all(s.flags & FLAG_WATCHDOG_HOLD for s in tail)
    assert all(np.array_equal(s.applied, tail[0].applied) for s in tail)
    info = request(session, keys.robot_info(ROBOT), InfoRequest(), RobotInfo)
    assert info.parameters["mode"] == "realtime" and info.parameters["realtime_ticks"] > 0


@pytest.mark.integration
def test_a_realtime_reset_moves_like_an_arm_never_in_one_sample(live):
    """In real time the arm goes far (commands along a slow path), then a reset brings it home:
    along a bounded-velocity path, every published state within the velocity limit times
    one tick (times the tick gap) of the one before, measured and applied alike."""
    session, _ = live
    raw: list[bytes] = []
    lock = threading.Lock()

    def on_state(sample) -> None:
        with lock:
            raw.append(sample.payload.to_bytes())

    far = ARM.home + np.array([0.6, 0.3, 0.5, -0.4, 0.8, 0.5, -0.6])
    sub = session.declare_subscriber(keys.robot_state(ROBOT), on_state)
    pub = session.declare_publisher(keys.robot_command(ROBOT))
    try:
        request(session, keys.robot_reset(ROBOT), ResetRequest(seq=1, stamp=0.0, client=CLIENT),
                JointState)  # fmt: skip
        path = slow_path(ARM.home, far, 0.3 * ARM.velocity_limit, 100.0)
        for seq, row in enumerate([*path, *[far] * 30], start=1):  # real-time commands there
            pub.put(encode(cmd(seq, row)))
            time.sleep(0.01)
        t0 = time.monotonic()
        reply = request(
            session, keys.robot_reset(ROBOT), ResetRequest(seq=2, stamp=0.0, client=CLIENT),
            JointState, timeout=15.0,
        )  # fmt: skip
        took = time.monotonic() - t0
        for seq in range(1, 11):  # real time again: from the pose it rests at, no jump either
            pub.put(encode(cmd(seq, ARM.home)))
            time.sleep(0.01)
        time.sleep(0.1)
    finally:
        sub.undeclare()
        pub.undeclare()
    with lock:
        states = [decode(b, JointState, {"J": 7}) for b in raw]
    assert np.max(np.abs(reply.position - ARM.home)) < 0.05  # home, at rest
    assert took > 0.5  # a move, not a teleport (0.8 rad at <= 0.9 x 4 rad/s, then 0.5 s held)
    step = ARM.velocity_limit / 100.0
    encoder = 2 * np.pi / 2**14
    for a, b in itertools.pairwise(states):
        gap = b.tick - a.tick if b.tick > a.tick else 1  # the reset restarts the tick count
        assert np.all(np.abs(b.applied - a.applied) <= step * gap + 1e-9), (a.tick, b.tick)
        jump = np.abs(b.position - a.position)
        assert np.all(jump <= step * gap + 2 * encoder), (a.tick, b.tick, jump)
    assert any(np.max(np.abs(s.position - far)) < 0.1 for s in states)  # it got there


@pytest.mark.integration
def test_bad_requests_get_error_replies_and_the_service_survives(live):
    session, proc = live
    step_key = keys.robot_step(ROBOT)
    # Wrong length.
    with pytest.raises(RemoteError, match=r"decode_error.*J=6"):
        request(session, step_key, cmd(1, np.zeros(6)), JointState)
    assert_alive(session)
    # NaN.
    with pytest.raises(RemoteError, match="NaN"):
        request(session, step_key, cmd(1, np.full(7, np.nan)), JointState)
    assert_alive(session)
    # Malformed bytes.
    err = raw_query(session, step_key, b"\xc1\xff garbage")
    assert err.code == "decode_error"
    assert_alive(session)
    # Wrong schema version.
    body = msgpack.unpackb(encode(cmd(1, ARM.home)))
    body["v"] = 99
    err = raw_query(session, step_key, msgpack.packb(body, use_bin_type=True))
    assert err.code == "decode_error" and "version" in err.message
    assert_alive(session)
    # Wrong message type on the trajectory queryable.
    err = raw_query(session, keys.robot_trajectory(ROBOT), encode(cmd(1, ARM.home)))
    assert err.code == "decode_error" and "TrajectoryRequest" in err.message
    assert_alive(session)
    assert proc.poll() is None


def test_cli_rejects_bad_config():
    """Argument errors exit with a message instead of a traceback (no Zenoh needed)."""
    out = subprocess.run(
        [sys.executable, "-m", "services.robot_emulator", "--physics-hz", "100"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "physics_hz must be >= 500" in out.stderr


def test_config_fields_reach_the_cli():
    from services.robot_emulator.__main__ import build_parser, config_from_args

    args = build_parser().parse_args(
        ["--robot", "r2", "--seed", "5", "--noise", "0.001", "--payload", "1.5",
         "--command-delay", "2", "--measurement-delay", "0", "--physics-hz", "1000",
         "--watchdog", "0.5"]
    )  # fmt: skip
    cfg = config_from_args(args)
    assert cfg == replace(
        EmulatorConfig(), robot_id="r2", seed=5, noise_std=0.001, payload_kg=1.5,
        command_delay_ticks=2, measurement_delay_ticks=0, physics_hz=1000.0,
        watchdog_timeout_s=0.5,
    )  # fmt: skip
    ideal = config_from_args(build_parser().parse_args(["--plant", "ideal", "--seed", "2"]))
    assert ideal == plant_config("ideal", seed=2)  # unset flags keep the profile's values


def test_core_one_commander_at_a_time():
    """A second client is refused (not applied, flagged, holder named) while the first
    holds the lease; its lockstep requests are refused as busy; once the first's token
    goes, the second is accepted."""
    with SeaArm(EmulatorConfig(seed=2)) as sim:
        core = EmulatorCore(sim)
        other = ARM.home.copy()
        other[0] += 0.01
        core.command(cmd(1, ARM.home, client="first"))
        core.command(cmd(2, other, client="second"))
        state = core.realtime_tick()
        assert state.commander == "first" and state.flags & FLAG_NOT_COMMANDER
        np.testing.assert_allclose(state.applied, ARM.home, atol=1e-12)
        assert not core.realtime_tick().flags & FLAG_NOT_COMMANDER  # one flag per refusal
        for request_it in (
            lambda: core.step(cmd(3, other, client="second")),
            lambda: core.reset(ResetRequest(seq=1, stamp=0.0, client="second")),
        ):
            with pytest.raises(RequestRejected, match="'first' commands") as exc:
                request_it()
            assert exc.value.code == "busy"
        assert core.realtime_tick().flags & FLAG_NOT_COMMANDER  # refused requests flag too
        core.command(cmd(4, other, client=""))  # no client id: logged and dropped
        with pytest.raises(RequestRejected, match="without a client id"):
            core.step(cmd(4, other, client=""))
        core.commander_token("first", present=False)  # the first client left
        core.command(cmd(5, other, client="second"))
        state = core.realtime_tick()
        assert state.commander == "second" and not state.flags & FLAG_NOT_COMMANDER
        np.testing.assert_allclose(state.applied, other, atol=1e-12)


@pytest.mark.integration
def test_lease_follows_the_commanders_liveliness(live):
    """Over Zenoh: while the first client (with its liveliness token) streams, the second
    client's commands never reach the joints and the state names the first; when the
    first undeclares its token the second is accepted within a few ticks."""
    session, _ = live
    a = CLIENT  # earlier tests of this module commanded as CLIENT: it may hold the lease
    request(session, keys.robot_reset(ROBOT), ResetRequest(seq=9, stamp=0.0, client=a), JointState)
    states: list[bytes] = []
    sub = session.declare_subscriber(
        keys.robot_state(ROBOT), lambda s: states.append(s.payload.to_bytes())
    )
    pub = session.declare_publisher(keys.robot_command(ROBOT))
    token = declare_commander(session, ROBOT, a)
    mine, theirs = ARM.home.copy(), ARM.home.copy()
    theirs[0] += 0.02
    try:
        for seq in range(1, 41):
            pub.put(encode(cmd(seq, mine, client=a)))
            pub.put(encode(cmd(seq, theirs, client="b")))
            time.sleep(0.01)
        n_during = len(states)
        token.undeclare()
        t_left = time.monotonic()
        for seq in range(41, 81):
            pub.put(encode(cmd(seq, theirs, client="b")))
            time.sleep(0.01)
    finally:
        sub.undeclare()
        pub.undeclare()
    decoded = [decode(raw, JointState, {"J": 7}) for raw in states]
    during = decoded[5:n_during]
    assert during and all(s.commander == a for s in during)
    assert not any(np.allclose(s.applied, theirs) for s in during)
    assert any(s.flags & FLAG_NOT_COMMANDER for s in during)
    after = decoded[n_during:]
    assert any(s.commander == "b" for s in after), "second client never got the lease"
    assert after[-1].commander == "b" and np.allclose(after[-1].applied, theirs, atol=1e-9)
    assert time.monotonic() - t_left < 5


def test_core_arm_keeps_moving_through_missed_ticks_and_states_count_up():
    """A stalled loop skips ticks, but the arm's servos do not stop: the missed ticks are
    simulated with the setpoint held, the tick counter says so, and the published states'
    seq still counts up by one (a gap there would be a lost message, not a missed tick)."""
    goal = ARM.home + 0.05
    tracks = {}
    for missed in (0, 4):
        with SeaArm(EmulatorConfig(seed=3)) as sim:
            c = EmulatorCore(sim)
            c.command(cmd(1, goal))
            first = c.realtime_tick()
            c.info(InfoRequest(seq=1, stamp=0.0))  # a reply between states takes no state seq
            after = c.realtime_tick(missed_ticks=missed)
            tracks[missed] = after
            assert after.seq == first.seq + 1
            assert after.tick == first.tick + 1 + missed
            params = c.info(InfoRequest(seq=2, stamp=0.0)).parameters
            assert params["realtime_missed_ticks"] == missed
    # 4 more ticks toward the goal under the held setpoint: the arm got further
    moved = {m: np.abs(s.position - ARM.home).sum() for m, s in tracks.items()}
    assert moved[4] > moved[0] * 1.5, moved


def _published_jumps_within_the_limit(states: list[JointState], true_q: list) -> None:
    """Each state's applied setpoint within the velocity limit x one tick (x the tick gap) of
    the state before, and so the arm's true link angle (+ 2 % of a tick's limit for the
    spring's overshoot). The measured position is the bridge's newest sample, 0-20 ms old
    (sea_arm.py): two published samples can be up to one tick more of motion apart."""
    step = ARM.velocity_limit / 100.0
    encoder = 2 * np.pi / 2**14
    for (a, qa), (b, qb) in itertools.pairwise(zip(states, true_q, strict=True)):
        gap = b.tick - a.tick
        assert gap >= 1
        assert np.all(np.abs(b.applied - a.applied) <= step * gap + 1e-9), (a.tick, b.tick)
        assert np.all(np.abs(qb - qa) <= 1.02 * step * gap), (a.tick, b.tick, qb - qa)
        jump = np.abs(b.position - a.position)
        assert np.all(jump <= step * (gap + 1) + 2 * encoder), (a.tick, b.tick, jump)


def test_core_no_published_jump_above_the_velocity_limit_in_any_real_time_mode():
    """Issue 27, every real-time mode the emulator plays, asked to jump: position commands to a
    far pose; a feedforward stream whose q_f swings 0.6 rad every 15 samples; a stop ahead of
    it and the resume; q_f late (the robot's linear filter, then none); missed ticks; the
    watchdog hold of a silent stream; a position command again. Published states move
    within the velocity limit x one tick (x the tick gap), applied and measured."""
    far = ARM.home + np.array([0.5, -0.3, 0.4, 0.6, -0.8, 0.7, -0.9])
    far = np.clip(far, ARM.lower + 0.05, ARM.upper - 0.05)
    taps = np.zeros((7, 3, 7))
    taps[:, 1, :] = np.eye(7) * 1.5  # a filter that exaggerates: its q_f jumps too
    with SeaArm(EmulatorConfig(seed=5)) as sim:
        c = EmulatorCore(sim)
        states, true_q = [], []

        def tick(missed: int = 0) -> None:
            states.append(c.realtime_tick(missed_ticks=missed))
            true_q.append(sim.true_state[0])

        for seq in range(1, 31):
            c.command(cmd(seq, far))
            tick()
        q0 = states[-1].applied
        for n in range(140):
            q_d = q0 + 0.002 * n
            q_f = q_d + (0.3 if (n // 15) % 2 else -0.3) if n < 100 else None
            if n == 80:
                c.take_feedforward_filter(FeedforwardFilter(
                    seq=1, stamp=0.0, taps=taps, bias=np.zeros(7), in_mean=q0, anchor=1,
                ))  # fmt: skip
            if n == 120:
                c.take_feedforward_filter(FeedforwardFilter(seq=2, stamp=0.0))  # cleared
            c.feedforward(FeedforwardCommand(
                seq=n, stamp=0.0, index=n, desired=q_d, feedforward=q_f, gain=0.4, delay=2,
                client=CLIENT, source="kbd",
            ))  # fmt: skip
            if n in (40, 60):
                c.stop(StopCommand(seq=n, stamp=0.0, hold=n == 40, source="kbd"))
            tick(3 if n in (50, 90) else 0)
        time.sleep(0.25)  # the stream goes silent: the watchdog holds
        for _ in range(5):
            tick()
        for seq in range(31, 61):  # a position command far again
            c.command(cmd(seq, ARM.home))
            tick()
    _published_jumps_within_the_limit(states, true_q)
    flags = [s.flags for s in states]
    for flag in (FLAG_RATE_LIMITED, FLAG_STOPPED, FLAG_FEEDFORWARD_LATE, FLAG_FEEDFORWARD_LINEAR,
                 FLAG_WATCHDOG_HOLD):  # fmt: skip
        assert any(f & flag for f in flags), flag  # every mode was played
    assert sum(f & FLAG_RATE_LIMITED != 0 for f in flags) > 50  # it was asked to jump
    assert max(b.tick - a.tick for a, b in itertools.pairwise(states)) == 4  # missed ticks


@pytest.mark.integration
def test_the_lease_cannot_be_taken_by_reading_the_holders_id(live):
    """Issue 25 item 1: a RobotClient claims the lease (robot/lease) and streams; another
    process reads the holder's id from robot/state and commands under it (stream, step,
    reset): nothing it sends is applied, its requests are refused "busy"."""
    session, _ = live
    from services.coordinator.clients.robot import RobotClient

    states: list[bytes] = []
    sub = session.declare_subscriber(
        keys.robot_state(ROBOT), lambda s: states.append(s.payload.to_bytes())
    )
    pub = session.declare_publisher(keys.robot_command(ROBOT))
    mine, theirs = ARM.home.copy(), ARM.home.copy()
    theirs[1] += 0.03  # not the pose an earlier test's client left the arm at
    with RobotClient(session, ROBOT, name="holder") as holder:
        holder.reset(ARM.home)
        try:
            for k in range(40):
                holder.send_command(mine)
                pub.put(encode(cmd(10_000 + k, theirs, client=holder.client)))  # spoofed
                time.sleep(0.01)
            refused = []
            step = cmd(20_000, theirs, client=holder.client)
            reset = ResetRequest(seq=1, stamp=0.0, position=theirs, client=holder.client)
            for key, spoof in ((keys.robot_step(ROBOT), step), (keys.robot_reset(ROBOT), reset)):
                with pytest.raises(RemoteError) as err:
                    request(session, key, spoof, JointState, 5.0, {"J": 7})
                refused.append(err.value.code)
        finally:
            sub.undeclare()
            pub.undeclare()
    decoded = [decode(raw, JointState, {"J": 7}) for raw in states]
    during = [s for s in decoded if s.commander == holder.client]
    assert len(during) > 10
    bad = [
        (s.commander, s.command_seq, s.flags)
        for s in decoded
        if np.allclose(s.applied, theirs, atol=1e-6)
    ]
    assert not bad, (bad, refused)
    assert any(s.flags & FLAG_NOT_COMMANDER for s in during)
    assert refused == ["busy", "busy"]


@pytest.mark.integration
def test_info_names_the_arm_and_the_announced_instance(live):
    """Issue 25 item 2 (endpoint side): RobotInfo carries the arm fingerprint and the
    instance id of the liveliness token that announced the endpoint."""
    session, _ = live
    info = request(session, keys.robot_info(ROBOT), InfoRequest(), RobotInfo, 5.0)
    assert info.fingerprint == ARM.fingerprint()
    announced = wait_for_service(session, "robot_emulator", robot=ROBOT, timeout=5)
    assert info.instance == "t" and info.instance in {s.instance for s in announced}
