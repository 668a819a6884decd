"""Jogging like MoveIt Servo (services/teleop/jog.py, keyboard.py): joint jog, home, the tool
frame, step jog and the hold timing keys."""

from __future__ import annotations

import time

import numpy as np
from fakes.node import FakeNode

from services.teleop.config import TeleopConfig
from services.teleop.jog import JogSample, jog_tick, jog_velocity, tool_to_base
from services.teleop.keyboard import STEP_M, KeyboardState, KeyEvent
from services.teleop.service import TeleopService
from shared import keys
from shared.codec import decode
from shared.messages import DesiredSetpoint, Twist
from shared.robot_description import load_arm

ARM = load_arm()
CFG = TeleopConfig(time_limit_s=None)


def test_keys_make_joint_jogs_home_and_tool_frame_samples() -> None:
    kb = KeyboardState(releases=True)
    kb.event(KeyEvent("3"), 0.0)
    s = kb.sample(0.01)
    assert s.deadman and s.joints is not None and s.joints[2] == kb.joint_speed
    assert np.count_nonzero(s.joints) == 1
    kb.event(KeyEvent("n"), 0.02)  # flip: the held joint now jogs the other way
    assert kb.sample(0.03).joints[2] == -kb.joint_speed
    kb.event(KeyEvent("3", "release"), 0.04)
    kb.event(KeyEvent("h"), 0.05)
    assert kb.sample(0.06).home
    kb.event(KeyEvent("h", "release"), 0.07)
    kb.event(KeyEvent("t"), 0.08)
    kb.event(KeyEvent("w"), 0.09)
    s = kb.sample(0.1)
    assert s.frame == "tool" and s.joints is None and s.twist[3] == kb.linear_speed


def test_step_jog_moves_one_step_per_press_whatever_the_repeats() -> None:
    kb = KeyboardState()  # no releases: the auto-repeat path
    kb.event(KeyEvent("x"), 0.0)
    kb.event(KeyEvent("w"), 0.0)
    step_s = STEP_M / kb.linear_speed
    for t in np.arange(0.03, 2 * step_s, 0.03):
        kb.event(KeyEvent("w", "repeat"), float(t))  # held: repeats do not extend it
    assert kb.sample(step_s - 0.01).deadman and not kb.sample(step_s + 0.01).deadman


def test_hold_timing_keys_are_bounded() -> None:
    kb = KeyboardState()
    first, repeat = kb.first_hold_s, kb.repeat_hold_s
    kb.event(KeyEvent("["), 0.0)
    assert kb.first_hold_s < first and kb.repeat_hold_s < repeat
    for _ in range(40):
        kb.event(KeyEvent("]"), 0.0)
    assert kb.first_hold_s == 2.0 and kb.repeat_hold_s == 0.5


def test_joint_jog_respects_the_velocity_scale_and_the_limit_margin() -> None:
    q = ARM.upper - CFG.limit_margin - 1e-4  # at the margin of every joint
    up = JogSample(np.zeros(6), True, 0.0, np.full(7, 10.0))
    qdot = jog_velocity(up, q, ARM, CFG)
    assert np.all(q + CFG.dt * qdot <= ARM.upper - CFG.limit_margin + 1e-12)
    down = JogSample(np.zeros(6), True, 0.0, np.full(7, -10.0))
    np.testing.assert_allclose(
        jog_velocity(down, ARM.home, ARM, CFG), -CFG.velocity_scale * ARM.velocity_limit
    )
    home = JogSample(np.zeros(6), True, 0.0, home=True, speed=0.2)
    start = ARM.home + 0.3
    tick = jog_tick(start, home, ARM, CFG)
    assert np.all(np.abs(tick.q_d - ARM.home) < np.abs(start - ARM.home))
    assert np.max(np.abs(tick.qdot)) <= 0.2 and tick.status == "ok"


def test_a_tool_frame_twist_is_turned_into_the_base_frame() -> None:
    R, _ = ARM.forward_kinematics(ARM.home)
    s = tool_to_base(JogSample(np.array([0, 0, 0, 0.05, 0, 0.0]), True, 0.0, frame="tool"),
                     ARM, ARM.home)  # fmt: skip
    np.testing.assert_allclose(s.twist[3:], R @ [0.05, 0, 0])
    assert s.frame == "base"


def test_the_service_jogs_one_joint_from_a_network_twist() -> None:
    node = FakeNode()
    service = TeleopService(node, ARM, CFG)  # type: ignore[arg-type]
    service.declare()
    jog = np.zeros(7)
    jog[4] = 0.2
    twist = Twist(seq=1, stamp=0.0, twist=np.zeros(6), joint_velocity=jog)
    node.send(keys.teleop_twist("fake"), twist)
    service.tick(0, time.monotonic())
    sp = decode(node.publishers[0].sent[-1], DesiredSetpoint, {"J": 7})
    moved = sp.position - ARM.home
    assert sp.status == "ok" and moved[4] > 0 and np.count_nonzero(moved) == 1
    node.send(keys.teleop_twist("fake"), Twist(seq=2, stamp=0.0, twist=np.zeros(6), frame="up"))
    service.tick(1, time.monotonic() + 0.2)  # an unknown frame is dropped: the input times out
    sp = decode(node.publishers[0].sent[-1], DesiredSetpoint, {"J": 7})
    assert sp.status == "input_lost"
