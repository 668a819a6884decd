"""The teleop screen's judgements (services/teleop/screen.py): honest states, counts per run,
the measured latencies, the pose and joints, a whole frame."""

from __future__ import annotations

import numpy as np
from rich.console import Console

from services.teleop.keyboard import KeyboardState
from services.teleop.screen import Monitor, arm_text, joints_text, render, status_text
from shared.messages import FLAG_FEEDFORWARD_LATE, FLAG_STOPPED, DesiredSetpoint, JointState
from shared.robot_description import load_arm

ARM = load_arm()
V = np.array([0, 0, 0, 0.05, 0, 0.0])


def _sp(commanded: np.ndarray, achieved: np.ndarray) -> DesiredSetpoint:
    return DesiredSetpoint(seq=1, stamp=0.0, position=ARM.home, joint_velocity=np.zeros(7),
                           commanded=commanded, achieved=achieved)  # fmt: skip


def _state(index: int, flags: int = 0, applied=None, velocity=None) -> JointState:
    applied = ARM.home if applied is None else applied
    velocity = np.zeros(7) if velocity is None else velocity
    return JointState(seq=1, stamp=0.0, tick=index, position=ARM.home, velocity=velocity,
                      applied=applied, flags=flags, command_seq=index, commander="rec")  # fmt: skip


def test_blocked_at_the_workspace_edge_is_not_moving() -> None:
    assert status_text(_sp(V, V), 0.0) == "moving"
    assert status_text(_sp(V, 0.01 * V), 0.0).startswith("blocked at the workspace edge")
    assert status_text(_sp(np.zeros(6), np.zeros(6)), 0.0) == "holding (zero twist)"


def test_counts_restart_per_run_and_states_say_stopped_or_replaying() -> None:
    m = Monitor("r", "keyboard", "")
    for n in range(200):
        m.robot_state(_state(n, FLAG_FEEDFORWARD_LATE if n < 10 else 0), n * 0.01)
    assert m.snapshot(2.0).fallback_ticks == 10 and m.snapshot(2.0).runs == 1
    for n in range(5):  # a new stream from index 0: the replay, its own counts
        m.robot_state(_state(n), 2.0 + n * 0.01)
    snap = m.snapshot(2.1)
    assert snap.runs == 2 and snap.fallback_ticks == 0 and snap.followed_ticks == 5
    m.robot_state(_state(6, FLAG_STOPPED), 2.2)
    assert arm_text(m.snapshot(2.2))[1].startswith("stopped: holding where you let go")
    m.setpoint(_sp(np.zeros(6), np.zeros(6)), 2.2)  # our q_d idle ...
    m.robot_state(_state(7, velocity=np.full(7, 0.3)), 4.0)  # ... while the arm moves
    assert arm_text(m.snapshot(4.0))[1].startswith("replaying, keys ignored")


def test_key_and_release_latencies_are_measured_on_the_robot_states() -> None:
    m = Monitor("r", "keyboard", "")
    m.robot_state(_state(0), 0.0)
    m.setpoint(_sp(V, V), 1.0)  # a key: our q_d moves
    m.robot_state(_state(1), 1.1)  # the robot's setpoint has not moved yet
    m.robot_state(_state(2, applied=ARM.home + 0.01), 1.29)
    m.setpoint(_sp(np.zeros(6), np.zeros(6)), 2.0)  # released
    m.robot_state(_state(3, FLAG_STOPPED), 2.015)
    coasted = _state(4, FLAG_STOPPED)
    coasted.position = ARM.home + 0.004  # the arm went on 4 mrad after the release
    m.robot_state(coasted, 2.03)
    snap = m.snapshot(2.1)
    assert abs(snap.key_to_move_ms - 290) < 1e-6 and abs(snap.release_to_hold_ms - 15) < 1e-6
    assert abs(snap.stop_mrad - 4.0) < 1e-6


def test_a_frame_shows_pose_joints_latency_and_the_jog_keys() -> None:
    m = Monitor("r", "keyboard", "driving", KeyboardState())
    m.setpoint(_sp(V, V), 0.0)
    m.robot_state(_state(0), 0.0)
    console = Console(width=160, record=True)
    console.print(render(m.snapshot(0.1)))
    text = console.export_text()
    for word in ("pose", "tool x", "joints", "to limit", "latency", "jog joint", "home",
                 "step jog", "frame base"):  # fmt: skip
        assert word in text, word
    near = ARM.lower + 0.05
    assert "0.05 to limit" in joints_text(ARM, near).plain
