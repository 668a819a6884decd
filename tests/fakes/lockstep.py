"""Lockstep fake robots for tests without services, answering with the real messages.

Each is the lockstep part of a `shared.robot.Robot` (reset, step, run_trajectory) around a
plant law in numpy, and replies with what a real endpoint sends: `JointState` and
`TrajectoryResponse` (shared/messages.py), built by `joint_state` / `trajectory_response`,
so code under test reads exactly the fields it would read from the robot.

    LagRobot()                    # y(t+1) = y(t) + A (u(t) - y(t)): exactly invertible
    CollectRobot("baxter")        # plays a first-order lag; fails on demand (collection)
    trajectory_response(q, applied=q_c)     # any plant's N x J response as the message
"""

from __future__ import annotations

import threading

import numpy as np

from shared.messages import JointState, TrajectoryResponse

LAG = 0.25  # LagRobot's per-tick lag coefficient


def joint_state(
    position: np.ndarray, applied: np.ndarray | None = None, tick: int = 0
) -> JointState:
    """The state message of one tick (velocity zero: the lockstep fakes do not model it)."""
    q = np.asarray(position, dtype=np.float64)
    u = q if applied is None else np.asarray(applied, dtype=np.float64)
    return JointState(seq=tick, stamp=0.0, tick=tick, position=q.copy(), velocity=np.zeros_like(q),
                      applied=u.copy())  # fmt: skip


def trajectory_response(
    position: np.ndarray, applied: np.ndarray | None = None, flags: np.ndarray | None = None
) -> TrajectoryResponse:
    """The reply to a lockstep trajectory: row i one tick after command row i."""
    q = np.asarray(position, dtype=np.float64)
    u = q if applied is None else np.asarray(applied, dtype=np.float64)
    f = np.zeros(len(q), np.int64) if flags is None else np.asarray(flags, np.int64)
    return TrajectoryResponse(seq=0, stamp=0.0, position=q.copy(), velocity=np.zeros_like(q),
                              applied=u.copy(), flags=f)  # fmt: skip


class LagRobot:
    """Each joint: y(t+1) = y(t) + A (u(t) - y(t)): lags like the real arm, exactly invertible."""

    robot = "lag"

    def __init__(self, lag: float = LAG, joints: int = 7) -> None:
        self.lag = lag
        self.y = np.zeros(joints)
        self.tick = 0

    def reset(self, position=None) -> JointState:
        self.y = np.array(position, float)
        self.tick = 0
        return joint_state(self.y)

    def step(self, command) -> JointState:
        self.y = self.y + self.lag * (np.asarray(command) - self.y)
        self.tick += 1
        return joint_state(self.y, command, self.tick)

    def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
        if reset:
            self.reset(start)
        out = np.array([self.step(u).position for u in command])
        return trajectory_response(out, command)


def first_order_lag(command: np.ndarray, gain: float = 0.2) -> np.ndarray:
    """A deterministic 'robot': first-order lag of the command (what was played is checkable)."""
    q = np.empty_like(command)
    x = command[0].copy()
    for i, u in enumerate(command):
        x += gain * (u - x)
        q[i] = x
    return q


class CollectRobot:
    """A `shared.robot.Robot` for collect (only run_trajectory): plays trajectories with
    `first_order_lag`, applies the command unchanged; can raise after `fail_after` calls."""

    def __init__(self, robot: str, fail_after: int | None = None, exc: type = RuntimeError):
        self.robot, self.fail_after, self.exc = robot, fail_after, exc
        self.calls: list[np.ndarray] = []
        self.lock = threading.Lock()

    def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
        with self.lock:
            self.calls.append(command)
            n = len(self.calls)
        assert reset and start is not None and np.array_equal(start, command[0])
        if self.fail_after is not None and n > self.fail_after:
            raise self.exc(f"{self.robot} broke")
        return trajectory_response(first_order_lag(command), command)
