"""Stop now, teleop side (services/teleop/stop.py): when the orders go out and when q_d
restarts at the robot's held pose."""

from __future__ import annotations

import numpy as np

from services.teleop.stop import REPEAT_TICKS, StopGate, commands_motion, input_still
from shared.messages import FLAG_STOPPED, JointState


def _state(flags: int, position: np.ndarray, speed: float = 0.0) -> JointState:
    return JointState(seq=1, stamp=0.0, tick=1, position=position, velocity=np.full(7, speed),
                      applied=position + 0.06, flags=flags)  # fmt: skip


def test_orders_follow_the_input_and_are_repeated_for_a_lost_sample() -> None:
    gate = StopGate()
    moving = [False] * 3 + [True] * 30 + [False] * 30 + [True] * 2
    orders = [gate.tick(m) for m in moving]
    sent = {i: o for i, o in enumerate(orders) if o is not None}
    # the first motion: resume (harmless), repeated; the release: hold at once, repeated
    assert sent[3] is False and sent[33] is True and sent[63] is False
    assert all(sent[33 + r] is True for r in REPEAT_TICKS)
    assert set(sent) == {3, 33, 63} | {3 + r for r in REPEAT_TICKS} | {33 + r for r in REPEAT_TICKS}
    assert gate.stops == 1


def test_held_pose_follows_the_measured_arm_until_it_is_at_rest() -> None:
    """The measured pose of each held state (not the setpoint, which the stop is still
    stepping back) until one shows the arm at rest; only while stopped."""
    gate = StopGate()
    pose = np.arange(7) * 0.1
    gate.tick(True)
    assert gate.held_pose(_state(FLAG_STOPPED, pose)) is None  # moving: never
    gate.tick(False)
    assert gate.held_pose(_state(0, pose)) is None  # the robot has not held yet
    np.testing.assert_array_equal(gate.held_pose(_state(FLAG_STOPPED, pose, 0.2)), pose)
    coasted = pose + 0.004
    np.testing.assert_array_equal(gate.held_pose(_state(FLAG_STOPPED, coasted, 0.01)), coasted)
    assert gate.held_pose(_state(FLAG_STOPPED, pose + 1)) is None  # at rest: adopted
    assert gate.held_pose(None) is None
    gate.tick(True)
    gate.tick(False)  # a new stop: its own held pose
    bad = pose.copy()
    bad[2] = np.nan
    assert gate.held_pose(_state(FLAG_STOPPED, bad)) is None
    np.testing.assert_array_equal(gate.held_pose(_state(FLAG_STOPPED, pose)), pose)


def test_motion_means_a_nonzero_accepted_twist() -> None:
    assert commands_motion("ok", np.array([0, 0, 0, 0.05, 0, 0]))
    assert not commands_motion("ok", np.zeros(6))
    assert not commands_motion("deadman_released", np.array([0, 0, 0, 0.05, 0, 0]))


def test_a_still_input_stops_a_moving_gate_once() -> None:
    v, z = np.array([0, 0, 0, 0.05, 0, 0]), np.zeros(6)
    assert input_still(True, z, None, False) and input_still(False, v, None, False)
    assert not input_still(True, v, None, False) and not input_still(True, z, None, True)
    assert not input_still(True, z, np.eye(7)[2] * 0.2, False)
    assert input_still(True, z, np.zeros(7), False)
    gate = StopGate()
    assert not gate.input_stopped()  # not moving: nothing to stop
    gate.tick(True)
    assert gate.input_stopped() and not gate.input_stopped()  # once
    assert gate.tick(False) is None and gate.stops == 1  # the tick has nothing new to send
