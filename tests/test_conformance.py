"""`flextrack check-robot`: the emulator passes it; a robot without a watchdog or clamping
does not. (The RR bridge passing it is in test_rr_bridge.py.)

State-rate tolerances are loosened here (the machine running the tests is shared); the rate
point itself is checked with the contract's 10 % in `flextrack check-robot` by default.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from fakes.lag_arm import LagArm
from typer.testing import CliRunner

from services.coordinator.cli.deploy import commands
from services.coordinator.context import CliContext
from services.coordinator.tools.conformance import (
    ConformanceConfig,
    _check_info,
    _FeedforwardPlan,
    _law_violations,
    _numbering_point,
    check_arm,
    run_conformance,
)
from services.rr_bridge.arm import ArmIdentity
from services.rr_bridge.bridge import Bridge, run_loop
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.service import robot_info, serve
from shared.codec import encode
from shared.feedforward_mode import FeedforwardPlayout
from shared.messages import FeedforwardCommand, JointState
from shared.robot_description import load_arm
from shared.transport import Node, ZenohSettings, open_session, wait_for_service

REPO = Path(__file__).resolve().parents[1]
ARM = load_arm()
LOOSE = ConformanceConfig(rate_tolerance=0.5)
DRILL = ConformanceConfig(rate_tolerance=0.5, drill_wait_s=5.0)
SHORT_DRILL = ConformanceConfig(rate_tolerance=0.5, drill_wait_s=2.0)  # a fault never shows
IDENTITY = ArmIdentity(ARM, "test")
ARMS = (ARM, load_arm(limb="right"))


def test_arm_point_checks_names_limits_and_fingerprint():
    """The "arm" point compares what the endpoint reports with the arm its names select."""
    info = robot_info(BridgeConfig(url="rr+tcp://x"), IDENTITY)
    assert check_arm(info, ARMS).passed
    right = robot_info(BridgeConfig(url="rr+tcp://x"), ArmIdentity(ARMS[1], "test"))
    assert check_arm(right, ARMS).passed and "baxter_right_arm" in check_arm(right, ARMS).detail
    assert not check_arm(right, (ARM,)).passed  # a right arm is not the left arm
    info.upper = info.upper - 0.2  # same names and fingerprint, other limits
    assert "upper" in check_arm(info, ARMS).detail and not check_arm(info, ARMS).passed
    info = robot_info(BridgeConfig(url="rr+tcp://x"), IDENTITY)
    info.fingerprint = "0" * 16
    assert "fingerprint" in check_arm(info, ARMS).detail and not check_arm(info, ARMS).passed
    info.joint_names = [f"right_j{i}" for i in range(7)]  # a Sawyer's names
    assert not check_arm(info, ARMS).passed


def test_info_point_rejects_inconsistent_limits():
    info = robot_info(BridgeConfig(url="rr+tcp://x"), IDENTITY)
    assert _check_info(info).passed
    info.lower = info.upper + 0.1
    assert not _check_info(info).passed
    info = robot_info(BridgeConfig(url="rr+tcp://x"), IDENTITY)
    info.modes = ["step"]
    assert "realtime" in _check_info(info).detail


def test_state_numbering_point_tells_lost_states_from_missed_ticks():
    z = np.zeros(7)

    def states(pairs):
        return [JointState(seq=q, stamp=0.0, tick=t, position=z, velocity=z, applied=z)
                for q, t in pairs]  # fmt: skip

    ok = states([(1, 1), (2, 2), (3, 5), (4, 6)] + [(k, k + 2) for k in range(5, 200)])
    point = _numbering_point(ok)
    assert point.passed and "tick gaps beyond them: 2" in point.detail
    shared_counter = states([(2 * k, k) for k in range(1, 200)])  # replies took every other seq
    assert not _numbering_point(shared_counter).passed
    backwards = states([(1, 1), (2, 2), (3, 1), (4, 2)])
    assert not _numbering_point(backwards).passed
    straggler = states([(9, 13)] + [(k, k - 9) for k in range(10, 160)])  # sent before a reset
    assert _numbering_point(straggler).passed
    back_mid_stream = states(
        [(k, k) for k in range(1, 100)] + [(k, k - 50) for k in range(100, 160)]
    )
    point = _numbering_point(back_mid_stream)
    assert not point.passed and "seq 99 -> 100, tick 99 -> 50" in point.detail


def _played_stream(plan, late_arrivals=(), missed_ticks=(), gain_error=0.0):
    """States of a robot running the real FeedforwardPlayout on `plan`'s stream: the
    commands of `late_arrivals` reach it after their tick, the loop misses `missed_ticks`
    (the arm moves on the held setpoint, no state); gain_error breaks the robot's law."""
    J, delay, gain = plan.q_d.shape[1], plan.delay, plan.gain + gain_error
    playout = FeedforwardPlayout(joints=J)
    q = applied = plan.q_d[0].copy()
    states, pending = [], []
    for tick in range(plan.n_ticks + delay + 2):
        if tick < plan.n_ticks:
            ff = None if tick in plan.late else plan.q_f[tick]
            cmd = FeedforwardCommand(0, 0.0, tick, plan.q_d[tick], ff, gain, delay)
            pending.append((tick + delay + 1 if tick in late_arrivals else tick, cmd))
        for arrive, cmd in [p for p in pending if p[0] <= tick]:
            pending.remove((arrive, cmd))
            playout.submit(cmd)
        if tick in missed_ticks:
            q = 0.5 * q + 0.5 * applied
            continue
        out = playout.next_command(q, tick / 100.0)
        applied = applied if out.target is None else out.target
        states.append(JointState(seq=len(states), stamp=0.0, tick=tick, position=q.copy(),
                                 velocity=np.zeros(J), applied=applied.copy(), flags=out.flags,
                                 command_seq=out.index))  # fmt: skip
        q = 0.5 * q + 0.5 * applied  # reads first, then the arm moves toward the setpoint
    return states


def test_feedforward_law_check_survives_stalls_and_catches_a_wrong_law():
    """The feedforward point checks q_c(n) = q_f(n) - k (q - q_d(n - 1)) where it knows the
    robot's q and q_d(n - 1): not across a tick the robot missed, nor after a command that
    reached it too late (held). A wrong gain is caught even on such a stream."""
    plan = _FeedforwardPlan.around(ARM.lower / 2 + ARM.upper / 2, 0.1)

    def check(states):
        played = [(i, s) for i, s in enumerate(states) if 0 <= s.command_seq < plan.n_ticks]
        return (*_law_violations(states, played, plan), len(played))

    wrong, checked, played = check(_played_stream(plan))
    assert wrong == [] and checked == played - 1  # all but index 0 (no q_d(-1))
    wrong, checked, played = check(_played_stream(plan, {21, 22}, missed_ticks={12, 40}))
    assert wrong == [] and played // 2 <= checked < played - 4
    wrong, _, _ = check(_played_stream(plan, {21, 22}, missed_ticks={12}, gain_error=0.05))
    assert len(wrong) > plan.n_ticks // 2 and all(off > 1e-7 for _, off, _ in wrong)


@pytest.fixture
def router_endpoint(zenoh_router):
    return zenoh_router.endpoint


@pytest.mark.integration
def test_emulator_passes_check_robot(router_endpoint, tmp_path):
    with open(tmp_path / "emulator.log", "w") as log:
        emulator = subprocess.Popen(
            [sys.executable, "-m", "services.robot_emulator", "--robot", "conf",
             "--connect", router_endpoint],
            cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        with open_session(ZenohSettings(connect=(router_endpoint,))) as s:
            wait_for_service(s, "robot_emulator", robot="conf", timeout=60)
        ctx = CliContext(settings=ZenohSettings(connect=(router_endpoint,)), workdir=tmp_path)
        args = ["check-robot", "--robot", "conf", "--rate-tolerance", "0.5"]
        res = CliRunner().invoke(commands, args, obj=ctx)
        assert res.exit_code == 0, res.output + (tmp_path / "emulator.log").read_text()[-3000:]
        for point in ("state_rate", "command_response", "state_numbering", "clamp", "watchdog",
                      "stale_dropped"):  # fmt: skip
            assert point in res.output
        assert "FAIL" not in res.output
        assert "feedforward" in res.output and "not offered" not in res.output
        # the drills were not asked for: they say so instead of passing
        drills = [line for line in res.output.splitlines() if "not drilled" in line]
        assert len(drills) == 2 and all("not run" in line for line in drills), res.output
    finally:
        emulator.terminate()
        emulator.wait(10)


@pytest.mark.integration
def test_emulator_passes_the_fault_drills(router_endpoint, tmp_path):
    """check-robot's drills on the emulator, which fails like a real arm on request (SIGHUP
    freezes its sensor, SIGUSR1 / SIGUSR2 e-stop and release it): stale state detected and
    cleared, commands refused under the e-stop, holding; and halt_on_close."""
    with open(tmp_path / "emulator.log", "w") as log:
        emulator = subprocess.Popen(
            [sys.executable, "-m", "services.robot_emulator", "--robot", "drill",
             "--connect", router_endpoint, "--emulate-faults"],
            cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    signals = {"stale": signal.SIGHUP, "resume": signal.SIGHUP, "estop": signal.SIGUSR1,
               "release": signal.SIGUSR2}  # fmt: skip
    asked: list[str] = []

    def drill(step: str) -> None:
        asked.append(step)
        os.kill(emulator.pid, signals[step])

    try:
        with open_session(ZenohSettings(connect=(router_endpoint,))) as s:
            wait_for_service(s, "robot_emulator", robot="drill", timeout=60)
            results = run_conformance(s, "drill", ARMS, DRILL, drill)
    finally:
        emulator.terminate()
        emulator.wait(10)
    by_name = {r.name: r for r in results}
    assert all(r.passed for r in results), [(r.name, r.detail) for r in results if not r.passed]
    assert asked == ["stale", "resume", "estop", "release"]
    assert "timestamp" in by_name["stale"].detail and "cleared" in by_name["stale"].detail
    assert "e-stop" in by_name["estop"].detail and "cleared" in by_name["estop"].detail
    assert "lease free" in by_name["halt_on_close"].detail


@pytest.mark.integration
def test_check_robot_catches_missing_watchdog_and_clamping(router_endpoint):
    """The same bridge logic with its watchdog and limits switched off, and an arm whose
    stalled state its adapter cannot tell, must fail exactly those points (no watchdog: a
    closed client leaves it driving too; the e-stop it reports passes): the check is not a
    rubber stamp."""
    config = BridgeConfig(url="rr+tcp://fake", robot_id="unsafe")
    settings = ZenohSettings(connect=(router_endpoint,))
    arm = LagArm(ARM.home)
    bridge = Bridge(arm, ARM, config)
    bridge.filter.watchdog_timeout_s = float("inf")
    bridge.filter.lower = np.full(7, -np.inf)
    bridge.filter.upper = np.full(7, np.inf)
    with Node(settings, robot="unsafe", service="rr_bridge", instance="0") as node:
        pub = serve(node, bridge, config)
        node.announce()
        loop = threading.Thread(
            target=run_loop,
            args=(bridge, lambda s: pub.put(encode(s)),
                  lambda: node.stopping, config.rate_hz),
            daemon=True,
        )  # fmt: skip
        loop.start()
        try:
            with open_session(settings) as s:
                results = run_conformance(
                    s, "unsafe", ARM, SHORT_DRILL, lambda step: _lag_drill(arm, step)
                )
        finally:
            node.stop()
            loop.join(5)
    failed = {r.name for r in results if not r.passed}
    assert failed == {"clamp", "watchdog", "halt_on_close", "stale"}, [
        (r.name, r.detail) for r in results
    ]


def _lag_drill(arm: LagArm, step: str) -> None:
    """The drills on a LagArm: its state freezes unseen (no stale detection), or it reports
    an e-stop."""
    arm.frozen = step == "stale"
    arm.fault = "robot reports an e-stop" if step == "estop" else ""
