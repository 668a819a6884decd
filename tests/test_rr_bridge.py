"""Robot Raconteur bridge: safety filter, motions, stale samples and robot identity (pure);
the adapters against the timing-faithful fakes (tests/fakes/baxter_rr.py,
tests/fakes/std_robot_rr.py); then end to end on loopback: fake -> `python -m
services.rr_bridge` -> `flextrack check-robot`, and what the fake saw afterwards."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fakes.bridged import REPO, BridgedRobot, BridgeProcess, stop_fake
from fakes.lag_arm import LagArm
from typer.testing import CliRunner

from services.coordinator.cli.deploy import commands
from services.coordinator.clients.robot import RobotClient
from services.coordinator.context import CliContext
from services.coordinator.tools.conformance import ConformanceConfig, run_conformance
from services.rr_bridge.arm import ArmConnectionError
from services.rr_bridge.bench import delay_by_xcorr, excitation
from services.rr_bridge.bridge import Bridge, Motion, slow_path
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.connect import connect_arm
from services.rr_bridge.identity import ArmMismatch, ReportedJoints, match_arm
from services.rr_bridge.service import BridgeBackend, robot_info
from shared import keys
from shared.messages import (
    FLAG_FAULT,
    FLAG_STALE_STATE,
    FLAG_STOPPED,
    FeedforwardCommand,
    InfoRequest,
    JointCommand,
    JointState,
    ResetRequest,
    RobotInfo,
    StopCommand,
    now,
)
from shared.robot import RobotFaulted
from shared.robot_description import load_arm
from shared.transport import (
    RequestRejected,
    ZenohSettings,
    free_port,
    open_session,
    request,
    wait_for_service,
)

ARM = load_arm()


def test_slow_path_respects_speed_and_ends_at_goal():
    start, goal = ARM.home, ARM.home + np.linspace(-0.5, 0.5, 7)
    rows = slow_path(start, goal, speed=0.3, rate_hz=100.0)
    np.testing.assert_allclose(rows[-1], goal)
    speed = np.abs(np.diff(np.vstack([start, rows]), axis=0)) * 100.0
    assert speed.max() <= 0.3 * 1.001


def _spin(bridge: Bridge, stop: threading.Event) -> None:
    t = 0.0
    while not stop.is_set():
        t += 0.01
        bridge.tick(t)
        stop.wait(0.0005)


def test_bridge_motions_row_convention_and_settling():
    arm = LagArm(ARM.home)
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused", settle_timeout_s=3.0))
    bridge._motions.append(Motion(rows=ARM.home[None, :]))  # as if a query were playing
    assert not bridge.submit(ARM.home, 1, 0.0), "real-time commands wait while a motion plays"
    bridge._motions.clear()
    stop = threading.Event()
    thread = threading.Thread(target=_spin, args=(bridge, stop), daemon=True)
    thread.start()
    try:
        rows = ARM.home + np.outer(np.linspace(0, 0.05, 30), np.ones(7))
        m = bridge.run(Motion(rows=rows), timeout=10)
        assert len(m.position) == len(m.applied) == 30
        np.testing.assert_allclose(m.applied, rows)  # slow enough: nothing limited
        # response row i is what the arm read one tick after row i was commanded
        lag = ARM.home.copy()
        for i, row in enumerate(rows):
            lag = lag + 0.2 * (row - lag)
            np.testing.assert_allclose(m.position[i], lag, atol=1e-12)
        goal = ARM.home - 0.2
        done = bridge.move_to(goal)
        assert done.settled and np.max(np.abs(done.position[-1] - goal)) < 0.01
        steps = np.abs(np.diff(np.array(arm.commands), axis=0))
        assert steps.max() <= 0.3 / 100 * 1.001  # reset moved at reset_speed, not faster
    finally:
        stop.set()
        thread.join()


def test_stale_samples_are_flagged_in_states_and_motion_responses():
    arm = LagArm(ARM.home)
    arm.stale_every = 3  # every third read repeats the previous sample, as the server does
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused"))
    flags = [bridge.tick(k * 0.01).flags & FLAG_STALE_STATE for k in range(1, 10)]
    assert [bool(f) for f in flags] == [k % 3 == 0 for k in range(2, 11)]
    assert bridge.stale_count == 3
    m = Motion(rows=np.repeat(ARM.home[None, :], 6, axis=0))
    bridge._motions.append(m)
    while not m.done.is_set():
        bridge.tick(0.0)
    stale_rows = [i for i, f in enumerate(m.flags) if f & FLAG_STALE_STATE]
    assert stale_rows and len(stale_rows) == 2, m.flags  # the rows whose response repeated


def test_a_stalled_loop_shows_as_a_tick_gap_not_a_seq_gap():
    bridge = Bridge(LagArm(ARM.home), ARM, BridgeConfig(url="rr+tcp://unused"))
    first = bridge.tick(0.01)
    bridge.skip_ticks(3)  # run_loop after a 40 ms stall
    after = bridge.tick(0.05)
    assert (after.seq - first.seq, after.tick - first.tick) == (1, 4)


def test_bridge_starts_from_the_arm_setpoint_not_its_drooping_pose():
    arm = LagArm(ARM.home - 0.01)  # measured below the setpoint, as under gravity
    arm.initial_setpoint = ARM.home.copy()
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused"))
    np.testing.assert_allclose(bridge.tick(0.0).applied, ARM.home)


def test_bridge_limits_setpoints_to_the_arms_own_position_mode_speed():
    """The standard Baxter driver moves at Baxter's position-mode ratio (0.3 by default),
    whatever the bridge asks: the filter's velocity limit is scaled by the arm's ratio, so
    an applied setpoint is one the arm can follow."""
    arm = LagArm(ARM.home)
    arm.speed_scale = 0.3
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused"))
    np.testing.assert_allclose(bridge.filter.max_step, ARM.velocity_limit * 0.3 / 100.0)
    assert bridge.submit(ARM.home + 0.5, 1, 0.0)
    state = bridge.tick(0.0)
    np.testing.assert_allclose(np.abs(state.applied - ARM.home), ARM.velocity_limit * 0.003)
    assert BridgeBackend(bridge, bridge.config).info_parameters()["velocity_scale"] == 0.3


def test_bench_excitation_is_gentle_and_xcorr_finds_a_known_delay():
    rows = excitation(ARM.home, joint=2, amplitude=0.05, seconds=10.0, rate_hz=100.0)
    assert np.max(np.abs(rows[:, 2] - ARM.home[2])) == pytest.approx(0.05)
    np.testing.assert_allclose(rows[[0, -1]], ARM.home[None, :].repeat(2, 0), atol=1e-12)
    assert np.max(np.abs(np.diff(rows[:, 2]))) * 100 < 0.5  # rad/s: no jump anywhere
    assert np.all(rows[:, [0, 1, 3, 4, 5, 6]] == ARM.home[[0, 1, 3, 4, 5, 6]])
    t = np.arange(2000) * 0.01
    u = np.sin(2 * np.pi * 0.7 * t) + np.sin(2 * np.pi * 1.3 * t + 1)
    y = np.interp(t - 0.037, t, u)  # u delayed by 37 ms
    assert delay_by_xcorr(u, y, 0.01) == pytest.approx(0.037, abs=0.002)


# --- which robot: identity.match_arm ----------------------------------------------------------
def _reported(limbs=("left",), source="test robot", **edit) -> ReportedJoints:
    arms = [load_arm(limb=limb) for limb in limbs]
    cat = {k: np.concatenate([getattr(a, k) for a in arms]) for k in ("lower", "upper")}
    velocity = np.concatenate([a.velocity_limit for a in arms])
    names = tuple(n for a in arms for n in a.joint_names)
    values = {"names": names, **cat, "velocity": velocity, **edit}
    return ReportedJoints(source, **values)


def test_match_arm_selects_a_limb_of_the_14_joint_driver():
    for limb, first in (("left", 0), ("right", 7)):
        desc, index = match_arm(_reported(("left", "right")), limb)
        assert desc.robot_model == f"baxter_{limb}_arm"
        np.testing.assert_array_equal(index, np.arange(first, first + 7))
    desc, index = match_arm(_reported(("right",)), "right")  # --right-arm driver: 7 joints
    assert desc.joint_names[0] == "right_s0" and list(index) == list(range(7))


def test_match_arm_refuses_other_robots_naming_both():
    sawyer = ReportedJoints(
        "rr+tcp://x (RethinkBridgedRobotics Sawyer)", tuple(f"right_j{i}" for i in range(7))
    )
    with pytest.raises(ArmMismatch, match=r"Sawyer.*right_j0.*baxter_left_arm \(7 joints left_s0"):
        match_arm(sawyer, "left")
    with pytest.raises(ArmMismatch, match="use --limb right"):
        match_arm(_reported(("right",)), "left")
    upper = ARM.upper.copy()
    upper[3] -= 0.3  # a Baxter with an edited e1 limit is not the arm the limits were made for
    with pytest.raises(ArmMismatch, match=r"left_e1 upper 2\.318 \(ours 2\.618\)"):
        match_arm(_reported(upper=upper), "left")


# --- the adapters against the timing-faithful fakes, in process --------------------------------
def _read_for(arm, seconds: float) -> list:
    samples, t0 = [], time.monotonic()
    for k in range(int(seconds * 100)):
        samples.append(arm.read())
        arm.command(samples[-1].position if arm.initial_setpoint is None else arm.initial_setpoint)
        time.sleep(max(0.0, t0 + 0.01 * (k + 1) - time.monotonic()))
    return samples


@pytest.mark.integration
def test_baxter_fake_repeats_samples_and_the_adapter_marks_them(fake):
    """baxter_rr_bridge's free-running 100 Hz state thread, read at our 100 Hz: some reads
    return the previous sample again (the adapter marks them not fresh), and the speed ratio
    set at connect is put back to Baxter's default on close, for both arms."""
    url = fake("baxter_rr.py")
    with connect_arm(url, limb="left", position_mode_speed=1.0) as arm:
        assert arm.identity.desc.robot_model == "baxter_left_arm"
        samples = _read_for(arm, 1.5)
    repeated = sum(not s.fresh for s in samples)
    pairs = itertools.pairwise(samples)
    identical = sum(np.array_equal(a.position, b.position) for a, b in pairs)
    # how many depends on the host's load (the server's threads oversleep); never none
    assert repeated == identical and 0 < repeated < len(samples), repeated
    seen = stop_fake(fake.procs[0])
    assert seen["speed_ratio"] == {"left": 0.3, "right": 0.3}
    assert seen["mode_calls"] == 0 and seen["commands"]["right"] == 0
    assert seen["setpoint_moved"]["right"] == 0.0


@pytest.mark.integration
def test_std_robot_fake_enables_switches_halt_first_and_drops_old_state_seqnos(fake):
    """The standard-robot fake, as abstract_robot.py: disabled at start (the adapter
    enables it), modes only from halt (a second client is refused), a command whose
    state_seqno is more than 10 states old is dropped; the adapter halts on close."""
    url = fake("std_robot_rr.py", "--robot", "baxter-left")
    with connect_arm(url, limb="left") as arm:
        with pytest.raises(ArmConnectionError, match="another client may be driving it"):
            connect_arm(url, limb="left")
        first, t0 = arm._state.InValue.seqno, time.monotonic()
        samples = _read_for(arm, 1.0)
        rate = (arm._state.InValue.seqno - first) / (time.monotonic() - t0)
        assert 30 < rate < 105, rate  # the driver's 100 Hz (slower when the host is loaded)
        arm._state_seqno -= 20  # answer a state 200 ms old: the driver must drop it
        arm.command(arm.initial_setpoint + 0.1)
        time.sleep(0.1)
        assert np.max(np.abs(arm.read().position - samples[-1].position)) < 1e-3
    seen = stop_fake(fake.procs[0])
    assert seen["enable_calls"] == 1 and seen["enabled"] and seen["mode"] == "halt"
    assert seen["dropped_state_seqno"] >= 1 and seen["dropped_seqno"] == 0
    assert seen["speed_ratio"] == 1.0  # never touched


# --- end to end on loopback: fake -> bridge process -> check-robot -----------------------------
def _check_robot(endpoint: str, robot: str, tmp_path: Path) -> tuple[int, dict]:
    ctx = CliContext(settings=ZenohSettings(connect=(endpoint,)), workdir=tmp_path)
    args = ["check-robot", "--robot", robot, "--json", "--rate-tolerance", "0.5"]
    res = CliRunner().invoke(commands, args, obj=ctx)
    return res.exit_code, json.loads(res.output)


# (fake, its arguments, --limb): the paper's bridge on the left arm; the standard Baxter
# driver in its default 14-joint form driving the right arm
E2E = [
    ("baxter_rr.py", (), "left"),
    ("std_robot_rr.py", ("--robot", "baxter"), "right"),
]


@pytest.mark.integration
@pytest.mark.parametrize("script,args,limb", E2E, ids=["baxter_rr_bridge-left", "std14-right"])
def test_bridge_end_to_end_passes_check_robot(fake, tmp_path, script, args, limb, zenoh_router):
    """check-robot passes with the limb's own description; afterwards the fake shows the
    other arm's command untouched, the speed ratio as found (Baxter: its 0.3 default; the
    standard robot: never changed), and the standard robot halted."""
    url = fake(script, *args)
    endpoint = zenoh_router.endpoint
    bridge = BridgeProcess(url, "rrbaxter", endpoint, tmp_path / "bridge.log", "--limb", limb)
    try:
        with open_session(ZenohSettings(connect=(endpoint,))) as s:
            wait_for_service(s, "rr_bridge", robot="rrbaxter", timeout=30)
        code, report = _check_robot(endpoint, "rrbaxter", tmp_path)
        failed = [c for c in report["checks"] if not c["passed"]]
        assert code == 0 and report["passed"], failed
        arm_point = next(c for c in report["checks"] if c["name"] == "arm")
        assert f"baxter_{limb}_arm" in arm_point["detail"]
        ff = next(c for c in report["checks"] if c["name"] == "feedforward")
        assert "law exact" in ff["detail"], ff  # the bridge runs the law at its own tick
    finally:
        bridge.stop()
    seen = stop_fake(fake.procs[0])
    other = "right" if limb == "left" else "left"
    if script == "baxter_rr.py":
        assert seen["speed_ratio"] == {"left": 0.3, "right": 0.3}, seen
        assert seen["commands"][other] == 0 and seen["setpoint_moved"][other] == 0.0, seen
        assert seen["commands"][limb] > 100 and seen["setpoint_moved"][limb] > 0.01, seen
    else:
        moved = np.array(seen["command_moved"])
        mine = slice(0, 7) if limb == "left" else slice(7, 14)
        theirs = slice(7, 14) if limb == "left" else slice(0, 7)
        assert np.all(moved[theirs] == 0.0) and moved[mine].max() > 0.01, seen
        assert seen["mode"] == "halt" and seen["speed_ratio"] == 1.0, seen
        assert seen["dropped_state_seqno"] <= 0.01 * seen["commands"], seen


@pytest.mark.integration
def test_std14_left_arm_is_driven_and_the_right_arm_untouched(fake, tmp_path, zenoh_router):
    url = fake("std_robot_rr.py", "--robot", "baxter")
    endpoint = zenoh_router.endpoint
    bridge = BridgeProcess(url, "rrleft", endpoint, tmp_path / "bridge.log")
    try:
        with open_session(ZenohSettings(connect=(endpoint,))) as s:
            wait_for_service(s, "rr_bridge", robot="rrleft", timeout=30)
            goal = ARM.home + np.array([0.05, 0, 0, 0, 0, 0, 0])
            for k in range(30):
                msg = JointCommand(seq=k + 1, stamp=now(), position=goal, client="test")
                key, dims = keys.robot_step("rrleft"), {"J": 7}
                state = request(s, key, msg, JointState, 10.0, dims, realtime=True)
        assert abs(state.position[0] - goal[0]) < 0.02, state.position
        with open_session(ZenohSettings(connect=(endpoint,))) as s:
            info = request(s, keys.robot_info("rrleft"), InfoRequest(), RobotInfo, 5.0)
        assert info.parameters["position_mode_speed"] == 0.3  # Baxter's, honoured
        assert info.parameters["velocity_scale"] == 0.3
    finally:
        bridge.stop()
    seen = stop_fake(fake.procs[0])
    moved = np.array(seen["command_moved"])
    assert moved[0] > 0.04 and np.all(moved[7:] == 0.0), seen
    assert seen["mode"] == "halt", seen


@pytest.mark.integration
def test_a_non_baxter_robot_is_refused_and_check_robot_fails(fake, tmp_path, zenoh_router):
    """A 7-joint standard robot that is not a Baxter (a Sawyer): the bridge refuses it
    (exit 2, naming both), so check-robot on that robot id fails."""
    url = fake("std_robot_rr.py", "--robot", "sawyer")
    endpoint = zenoh_router.endpoint
    bridge = BridgeProcess(url, "sawyer", endpoint, tmp_path / "bridge.log")
    assert bridge.proc.wait(60) == 2
    out = bridge.log.read_text()
    assert "Sawyer" in out and "right_j0" in out and "baxter_left_arm" in out, out
    code, report = _check_robot(endpoint, "sawyer", tmp_path)
    assert code == 1 and not report["passed"]
    seen = stop_fake(fake.procs[0])
    assert seen["commands"] == 0 and seen["mode"] == "halt" and seen["enable_calls"] == 0


@pytest.mark.integration
def test_bridge_reports_a_missing_rr_service_clearly(fake):
    url = fake("baxter_rr.py")
    res = subprocess.run(
        [sys.executable, "-m", "services.rr_bridge", "--url", url.replace("Baxter", "Nope"),
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "cannot connect to Robot Raconteur service" in res.stderr


# --- faults (issue 24): the endpoint refuses, says why, and holds where the arm is ----------
def _faulted_bridge() -> tuple[LagArm, Bridge]:
    arm = LagArm(ARM.home)
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused", robot_id="faulty"))
    for k in range(1, 5):
        assert bridge.submit(ARM.home + 0.01 * k, k, k * 0.01)
        bridge.tick(k * 0.01)
    return arm, bridge


def _refusals(bridge: Bridge) -> tuple[bool, str]:
    core = bridge.endpoint
    backend = BridgeBackend(bridge, BridgeConfig(url="rr+tcp://unused"))
    admitted = core.admit(JointCommand(seq=99, stamp=0.0, position=ARM.home, client="c"), "cmd")
    with pytest.raises(RequestRejected) as err:
        core.reset(ResetRequest(seq=1, stamp=0.0, client="c"), backend)
    return admitted, err.value.code


def test_a_lost_link_faults_the_endpoint_until_restart():
    arm, bridge = _faulted_bridge()
    arm.fail = ConnectionError("RobotRaconteur.ConnectionException: Connection closed")
    state = bridge.tick(0.1)
    assert state.flags & FLAG_FAULT and state.flags & FLAG_STALE_STATE
    assert "link to the robot lost" in bridge.endpoint.fault
    assert _refusals(bridge) == (False, "fault")
    info = robot_info(bridge.config, arm.identity, bridge.endpoint)
    assert "Connection closed" in info.parameters["fault"]
    arm.fail = None  # the link is back, but what the arm did meanwhile is unknown: latched
    assert bridge.tick(0.11).flags & FLAG_FAULT and arm.recoveries == 0


def test_a_reported_fault_ends_a_motion_and_clears_without_a_jump():
    """E-stop (reported by the robot): the playing motion ends with the reason, the arm is
    held where it sagged to, and once the robot is ready again the bridge holds that pose,
    not the setpoint from before the e-stop."""
    arm, bridge = _faulted_bridge()
    before = bridge.filter.applied.copy()
    m = Motion(rows=np.repeat((ARM.home + 0.1)[None], 50, axis=0))
    bridge._motions.append(m)
    bridge.tick(0.05)
    arm.fault = "robot reports estop"
    arm.q = arm.q - 0.2  # sagged while e-stopped
    assert bridge.tick(0.06).flags & FLAG_FAULT
    assert m.done.is_set() and "robot faulted: robot reports estop" in m.failed
    assert _refusals(bridge) == (False, "fault")
    arm.fault = ""
    assert bridge.tick(0.07).flags & FLAG_FAULT and arm.recoveries == 1  # re-entering
    state = bridge.tick(0.08)  # ... and the robot reports nothing wrong: cleared
    assert not state.flags & FLAG_FAULT and bridge.endpoint.fault == "" and arm.recoveries == 1
    np.testing.assert_allclose(state.applied, arm.commands[-1])
    assert np.max(np.abs(state.applied - before)) > 0.15  # held where it is, not before
    assert np.max(np.abs(state.applied - state.position)) < 0.01


def test_an_arm_that_stops_following_its_setpoint_is_a_latched_fault():
    """baxter_rr cannot report an e-stop: an arm far from the setpoint it holds for
    HOLD_ERROR_S is one; the setpoint then follows the arm, so re-enabling moves nothing."""
    arm, bridge = _faulted_bridge()
    arm.following = False
    t, flags = 0.1, 0
    for _ in range(400):
        t += 0.01
        flags = bridge.tick(t).flags
        if flags & FLAG_FAULT:
            break
    assert flags & FLAG_FAULT and "e-stopped or disabled" in bridge.endpoint.fault
    arm.following = True
    for _ in range(5):
        t += 0.01
        state = bridge.tick(t)
    assert state.flags & FLAG_FAULT  # latched: restart the bridge after re-enabling
    assert np.max(np.abs(state.applied - state.position)) < 0.01


# --- faults against fakes that fail like the real servers (issue 24) -------------------------
def _refused_step(r: BridgedRobot) -> RobotFaulted:
    with RobotClient(r.session, r.robot, timeout=5.0) as client, pytest.raises(RobotFaulted) as e:
        client.step(ARM.home)
    return e.value


@pytest.mark.integration
def test_a_killed_bridge_leaves_position_command_and_takeover_drives_again(faulty):
    """SIGKILL a bridge: the standard robot stays in position_command (neither abstract
    robot reacts to its client going). The next bridge is refused with the way out (exit 5,
    "--takeover"); one started with --takeover halts it, drives it, and leaves it halted."""
    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()
    r.bridge.proc.kill()
    r.bridge.proc.wait(10)
    refused = BridgeProcess(r.url, r.robot, r.endpoint, r.bridge.log.with_name("b2.log"))
    assert refused.proc.wait(60) == 5
    assert "--takeover" in refused.log.read_text()
    again = BridgeProcess(r.url, r.robot, r.endpoint, r.bridge.log.with_name("b3.log"),
                           "--takeover")  # fmt: skip
    try:
        goal = ARM.home + np.array([0.03, 0, 0, 0, 0, 0, 0])
        wait_for_service(r.session, "rr_bridge", robot=r.robot, timeout=30)
        with RobotClient(r.session, r.robot) as client:
            for _ in range(40):
                state = client.step(goal)
        assert not state.flags & FLAG_FAULT and abs(state.position[0] - goal[0]) < 0.02
    finally:
        again.stop()
    assert stop_fake(r.fake)["mode"] == "halt"


@pytest.mark.integration
def test_std_robot_disabled_in_invalid_state_with_no_position_command(faulty):
    """The C# driver: disabled in invalid_state at connect, joint_position_command always
    empty. The bridge enables it and holds the other arm at its measured pose."""
    r = faulty("std_robot_rr.py", ("--robot", "baxter", "--start-mode", "invalid_state",
                                   "--empty-position-command", "--sag", "0.005")).up()  # fmt: skip
    with RobotClient(r.session, r.robot) as client:
        for _ in range(5):
            client.step(ARM.home)
    r.bridge.stop()
    seen = stop_fake(r.fake)
    assert seen["enable_calls"] == 1 and seen["commands"] > 5 and seen["mode"] == "halt"
    assert max(seen["command_moved"][7:]) <= 0.005 + 1e-9, seen  # the right arm: its own pose


@pytest.mark.integration
def test_std_robot_estop_faults_and_re_enable_resumes_where_the_arm_is(faulty):
    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()
    r.wait_flag(FLAG_FAULT, present=False)
    r.signal(signal.SIGUSR1)  # e-stop
    r.wait_flag(FLAG_FAULT)
    assert "e-stop" in r.info().parameters["fault"]
    err = _refused_step(r)
    assert err.code == "fault" and "e-stop" in err.message and "\n" not in err.message
    time.sleep(0.5)  # the arm sags meanwhile
    r.signal(signal.SIGUSR2)  # released, re-enabled: the bridge re-enters position_command
    state = r.wait_flag(FLAG_FAULT, present=False)
    assert np.max(np.abs(state.applied - state.position)) < 0.05  # held where it sagged to
    assert r.info().parameters["fault"] == ""
    with RobotClient(r.session, r.robot) as client:
        assert not client.step(state.applied).flags & FLAG_FAULT
    r.bridge.stop()


@pytest.mark.integration
def test_std_robot_disable_communication_failure_and_error_fault_and_clear(faulty):
    """The operator disables the arm (SIGALRM: limp, invalid_state), later re-enables it; the
    driver loses the robot (SIGWINCH: communication_failure, empty joint arrays), later has
    it back; the robot reports an error (SIGPWR), later not. Each faults with its own reason
    (never "link lost") and clears holding where the arm is."""
    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()
    faults = ((signal.SIGALRM, "not enabled"), (signal.SIGWINCH, "communication"),
              (signal.SIGPWR, "reports an error"))  # fmt: skip
    for sig, reason in faults:
        r.wait_flag(FLAG_FAULT, present=False)
        r.signal(sig)
        r.wait_flag(FLAG_FAULT)
        assert reason in r.info().parameters["fault"], r.info().parameters["fault"]
        assert reason in _refused_step(r).message
        r.signal(sig)  # re-enabled / the robot back
        state = r.wait_flag(FLAG_FAULT, present=False)
        assert np.max(np.abs(state.applied - state.position)) < 0.05
    r.bridge.stop()
    assert stop_fake(r.fake)["mode"] == "halt"


@pytest.mark.integration
def test_std_robot_state_stale_by_its_own_timestamp(faulty):
    """ROS down behind the driver: the seqno counts on, the timestamp stops; the bridge
    faults on the timestamp and recovers when it moves again."""
    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()
    r.wait_flag(FLAG_FAULT, present=False)
    r.signal(signal.SIGHUP)
    r.wait_flag(FLAG_FAULT, timeout=3.0)
    assert "timestamp" in r.info().parameters["fault"]
    r.signal(signal.SIGHUP)
    r.wait_flag(FLAG_FAULT, present=False, timeout=3.0)
    r.bridge.stop()


@pytest.mark.integration
def test_std_robot_silent_link_drop_is_seen_within_a_second(faulty):
    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()
    r.wait_flag(FLAG_FAULT, present=False)
    t0 = time.monotonic()
    r.signal(signal.SIGSTOP)  # the server freezes: TCP stays open, nothing arrives
    r.wait_flag(FLAG_FAULT, timeout=5.0)
    assert time.monotonic() - t0 < 2.0
    assert "link is silent" in r.info().parameters["fault"]
    assert _refused_step(r).code == "fault"
    r.signal(signal.SIGCONT)  # the states flow again: re-synced to the measured pose
    state = r.wait_flag(FLAG_FAULT, present=False)
    assert np.max(np.abs(state.applied - state.position)) < 0.05
    r.bridge.stop()


@pytest.mark.integration
def test_baxter_rr_link_drop_mid_run_faults_and_exits_3(faulty):
    r = faulty("baxter_rr.py").up()
    r.wait_flag(FLAG_FAULT, present=False)
    r.fake.kill()
    r.fake.wait(10)
    r.wait_flag(FLAG_FAULT, timeout=5.0)
    assert "link to the robot lost" in r.info().parameters["fault"]
    assert r.bridge.stop(code=3) < 5.0


@pytest.mark.integration
def test_baxter_rr_slow_server_costs_one_bounded_tick_not_a_stall(faulty):
    r = faulty("baxter_rr.py", ("--slow-s", "3")).up()
    r.wait_flag(FLAG_FAULT, present=False)
    r.signal(signal.SIGHUP)  # every read now takes 3 s: past the 0.5 s call deadline
    t0 = time.monotonic()
    r.wait_flag(FLAG_FAULT, timeout=5.0)
    assert time.monotonic() - t0 < 2.0
    assert "missed its deadline" in r.info().parameters["fault"]
    assert r.bridge.stop(code=3) < 5.0  # SIGTERM is not held for 10 s by a slow call


@pytest.mark.integration
def test_baxter_rr_estop_it_cannot_report_is_caught_and_re_enable_does_not_jump(faulty):
    """baxter_rr cannot report an e-stop: the arm stops following its held setpoint, the
    bridge faults, and the server's setpoint follows the arm, so after re-enable the server
    does not drive the arm back to the old setpoint."""
    r = faulty("baxter_rr.py").up()
    before = r.wait_flag(FLAG_FAULT, present=False)
    r.signal(signal.SIGUSR1)
    r.wait_flag(FLAG_FAULT, timeout=5.0)
    assert "e-stopped or disabled" in r.info().parameters["fault"]
    time.sleep(0.3)
    at_enable = r.states[-1]
    r.signal(signal.SIGUSR2)  # re-enabled
    time.sleep(1.0)
    r.bridge.stop(code=3)
    q_left = np.array(stop_fake(r.fake)["q"][:7])
    # it stayed where it sagged to (it may sag on until the re-enable reaches the fake),
    # never driven back toward the setpoint it had before the e-stop
    away_then = np.max(np.abs(at_enable.position - before.position))
    away_now = np.max(np.abs(q_left - before.position))
    assert away_then > 0.2 and away_now > away_then - 0.03, (away_then, away_now)


def test_a_call_past_its_deadline_faults_until_the_next_reads_succeed():
    """A slow server or host (RR RequestTimeout): the server holds the last setpoint
    meanwhile, so the fault clears once reads succeed again (unlike a closed link)."""
    arm, bridge = _faulted_bridge()
    arm.fail = TimeoutError("RobotRaconteur.RequestTimeout Request timeout")
    assert bridge.tick(0.1).flags & FLAG_FAULT
    assert "missed its deadline" in bridge.endpoint.fault
    arm.fail = None
    bridge.tick(0.11)  # recover() asked
    assert not bridge.tick(0.12).flags & FLAG_FAULT and bridge.endpoint.fault == ""


@pytest.mark.integration
def test_baxter_rr_legacy_server_text_is_driven(faulty):
    """The Python 2 server registers `option version 0.4` / `end object` and no
    solveIKfast: the bridge connects, steps and restores the speed ratio the same."""
    r = faulty("baxter_rr.py", ("--legacy",)).up()
    with RobotClient(r.session, r.robot) as client:
        state = client.step(ARM.home)
    assert not state.flags & FLAG_FAULT
    r.bridge.stop()
    assert stop_fake(r.fake)["speed_ratio"] == {"left": 0.3, "right": 0.3}


@pytest.mark.integration
def test_two_bridges_on_one_baxter_rr_server_each_drive_only_their_limb(faulty, tmp_path):
    """One bridge per arm on one server: each commands only its own limb; they share the
    speed ratio (the server's), which the last to exit leaves at the restore value."""
    left = faulty("baxter_rr.py").up()
    right = BridgeProcess(left.url, "tworight", left.endpoint, tmp_path / "right.log",
                           "--limb", "right")  # fmt: skip
    try:
        wait_for_service(left.session, "rr_bridge", robot="tworight", timeout=30)
        goal = ARM.home + np.array([0.03, 0, 0, 0, 0, 0, 0])
        with RobotClient(left.session, left.robot) as client:
            for _ in range(20):
                client.step(goal)
        info = request(left.session, keys.robot_info("tworight"), InfoRequest(), RobotInfo, 5.0)
        assert info.model == "baxter_right_arm" and info.parameters["fault"] == ""
    finally:
        right.stop()
    left.bridge.stop()
    seen = stop_fake(left.fake)
    assert seen["setpoint_moved"]["left"] > 0.02 and seen["setpoint_moved"]["right"] < 0.01, seen
    assert seen["speed_ratio"] == {"left": 0.3, "right": 0.3}


def test_a_stop_through_the_endpoint_core_holds_the_bridges_stream_of_that_source_only():
    """robot/stop reaches the bridge through shared.robot_endpoint (EndpointCore.stop ->
    BridgeBackend.take_stop): a stop from another source is ignored, its own holds the
    stream (FLAG_STOPPED) and a resume plays the reference again."""
    bridge = Bridge(LagArm(ARM.home), ARM, BridgeConfig(url="rr+tcp://unused"))
    backend = BridgeBackend(bridge, BridgeConfig(url="rr+tcp://unused"))
    stops = {5: ("other", True), 10: ("kbd", True), 20: ("kbd", False)}
    held = []
    for n in range(30):
        q_d = ARM.home + 0.001 * n
        cmd = FeedforwardCommand(seq=n + 1, stamp=0.0, index=n, desired=q_d, feedforward=q_d,
                                 delay=2, client="c", source="kbd")  # fmt: skip
        assert bridge.submit_feedforward(cmd, n * 0.01)
        if n in stops:
            source, hold = stops[n]
            bridge.endpoint.stop(StopCommand(seq=n, stamp=0.0, hold=hold, source=source), backend)
        held.append(bool(bridge.tick(n * 0.01).flags & FLAG_STOPPED))
    assert not any(held[:10]), "a stop from another source holds nothing"
    assert all(held[11:20]) and not any(held[25:]), held


# check-robot's fault drills on the bridge, each fake failing like its real server when asked
DRILL_SIGNALS = {
    "std": ("std_robot_rr.py", ("--robot", "baxter-left"),
            {"stale": signal.SIGHUP, "resume": signal.SIGHUP, "estop": signal.SIGUSR1,
             "release": signal.SIGUSR2}),
    "baxter_rr": ("baxter_rr.py", (),
                  {"stale": signal.SIGSTOP, "resume": signal.SIGCONT, "estop": signal.SIGUSR1,
                   "release": signal.SIGUSR2}),
}  # fmt: skip


@pytest.mark.integration
@pytest.mark.slow  # ~8 s each; the emulator's drills (test_conformance) and the bridge's fault
# matrix (test_fault_clients) stay in the default suite
@pytest.mark.parametrize("server", ["std", "baxter_rr"])
def test_bridge_passes_the_fault_drills(faulty, server):
    """Stale state (the standard driver's frozen `ts`; baxter_rr: a frozen server, past the
    call deadline) detected within the bound and cleared; under the e-stop commands refused
    with the reason and the arm held; after the release the standard robot holds where it
    is, baxter_rr's e-stop (which it cannot report) stays latched until a restart."""
    script, args, signals = DRILL_SIGNALS[server]
    r = faulty(script, args).up()
    cfg = ConformanceConfig(rate_tolerance=0.5, drill_wait_s=5.0)
    with open_session(ZenohSettings(connect=(r.endpoint,))) as session:
        results = run_conformance(session, r.robot, (ARM, load_arm(limb="right")), cfg,
                                  lambda step: r.signal(signals[step]))  # fmt: skip
    by_name = {p.name: p for p in results}
    assert all(p.passed for p in results), [(p.name, p.detail) for p in results if not p.passed]
    assert "cleared" in by_name["stale"].detail
    latched = server == "baxter_rr"
    assert ("latched" in by_name["estop"].detail) == latched, by_name["estop"].detail
    r.bridge.stop(code=3 if latched else 0)
