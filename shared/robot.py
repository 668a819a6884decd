"""The robot endpoint contract (docs/protocol.md, "Robot endpoint contract") as a type.

A `Robot` is what every client and experiment drives: the coordinator's Zenoh client
(services/coordinator/clients/robot.py) and, in tests, numpy fakes. Like LeRobot's `Robot`
(`send_action` returns the action actually sent), every motion call returns what the robot
really did: a `JointState` carries `applied` (the setpoint after the safety filter) and
`flags` (what the filter did), a `TrajectoryResponse` the same per row.

    with make_robot(...) as robot:          # a context manager: close() on exit
        robot.info()                         # joint names, limits, rate, modes, fingerprint
        robot.reset(q0)                      # rest at q0 -> JointState
        robot.step(q_c)                      # lockstep: state one tick later
        robot.run_trajectory(q_c_rows)       # lockstep: row i = state one tick after row i
        robot.send_command(q_c)              # real time: one setpoint -> its seq
        robot.send_feedforward(n, q_d, q_f, k, D)   # feedforward mode: the law at the robot

The lockstep methods are optional for real robots (a bridge streams them in real time).
`state_losses` reads the contract's state numbering (seq one by one, tick per period): the
teleop run and check-robot both count lost states and missed ticks with it.
"""

from __future__ import annotations

import itertools
from typing import Protocol, Self, runtime_checkable

import numpy as np

from shared.errors import FlextrackError
from shared.messages import JointState, RobotInfo, TrajectoryResponse


@runtime_checkable
class Robot(Protocol):
    """One robot endpoint; `robot` is its id (the key prefix flextrack/<robot>/)."""

    robot: str

    def info(self) -> RobotInfo: ...

    def reset(self, position: np.ndarray | None = None) -> JointState:
        """Rest at `position` (None: the robot's home); the state once there."""
        ...

    def step(self, command: np.ndarray) -> JointState:
        """Lockstep: apply one setpoint q_c (rad); the state one 100 Hz tick later."""
        ...

    def run_trajectory(
        self, command: np.ndarray, start: np.ndarray | None = None, reset: bool = True
    ) -> TrajectoryResponse:
        """Lockstep: play N x J setpoints from rest at `start`; the N x J response."""
        ...

    def send_command(self, command: np.ndarray) -> int:
        """Real time: publish one setpoint; returns its sequence number."""
        ...

    def send_feedforward(
        self,
        index: int,
        desired: np.ndarray,
        feedforward: np.ndarray | None = None,
        gain: float = 0.0,
        delay: int = 0,
    ) -> int:
        """Feedforward mode (shared/feedforward_mode.py): reference sample `index` (q_d, and
        q_f once known), played by the robot at its own tick; returns the sequence number."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


def state_losses(log: list[tuple[float, JointState]]) -> tuple[int, int, list[float]]:
    """(states lost on the way, ticks the robot missed, arrival time of the state after each
    missed stretch) among published states, in arrival order. The robot numbers them one by
    one (seq) and stamps its own tick, so a seq gap is a lost message and a tick gap beyond
    it is a tick on which the robot published nothing: its loop stalled (docs/protocol.md).
    A repeat or a step back (a robot restart) is no gap."""
    lost = missed = 0
    missed_at: list[float] = []
    for (_, a), (arrival, b) in itertools.pairwise(log):
        seq_gap, tick_gap = max(0, b.seq - a.seq - 1), max(0, b.tick - a.tick - 1)
        lost += seq_gap
        if tick_gap > seq_gap:
            missed += tick_gap - seq_gap
            missed_at.append(arrival)
    return lost, missed, missed_at


class RobotFaulted(FlextrackError, RuntimeError):
    """The robot endpoint is faulted (docs/protocol.md point 9: link lost, e-stop, disabled,
    error, stale state): it refuses every command and holds the arm. Every client stops on
    it in one line, the robot's own reason in it; `code` and `message` as a refusal's."""

    code = "fault"

    def __init__(self, robot: str, reason: str):
        self.robot, self.reason = robot, " ".join(str(reason).split()) or "see robot/info"
        self.message = self.reason
        super().__init__(
            f"robot {robot!r} faulted: {self.reason}; it refuses commands and holds the arm"
        )

    @classmethod
    def from_refusal(cls, robot: str, message: str) -> RobotFaulted:
        """From a refusal's text ("step refused: robot faulted: <why>", "motion stopped:
        robot faulted: <why>"): the reason alone."""
        return cls(robot, message.rsplit("robot faulted:", 1)[-1].strip())


class ImplausibleEndpoint(FlextrackError, RuntimeError):
    """A robot endpoint whose replies contradict what it claims to be (a fake announced
    under a robot id, or a broken bridge): nothing it sends may be recorded."""


# A flexible-joint arm lags its command: its measured q one tick after a moving setpoint is
# never that setpoint (the emulator: 1-3 mrad behind at the slowest training motion; a real
# Baxter more). A reply with q == q_c on most of its moving rows is not a robot but an echo.
LAG_MOVING_RAD = 1e-4  # a row moves when its setpoint moved this much since the last row
LAG_EQUAL_RAD = 1e-7  # q within this of the setpoint is "equal"
LAG_MIN_ROWS = 10  # fewer moving rows say nothing


def lag_contradiction(applied: np.ndarray, measured: np.ndarray) -> str | None:
    """Why a lockstep reply (row i: q one tick after setpoint row i) cannot come from an arm
    that must lag, or None: q equal to the setpoint on most rows where the setpoint moves."""
    applied, measured = np.asarray(applied, float), np.asarray(measured, float)
    if applied.shape != measured.shape or applied.ndim != 2 or len(applied) < 2:
        return None
    moving = np.abs(np.diff(applied, axis=0)).max(axis=1) > LAG_MOVING_RAD
    if moving.sum() < LAG_MIN_ROWS:
        return None
    equal = np.abs(measured[1:] - applied[1:]).max(axis=1) < LAG_EQUAL_RAD
    hits = int((equal & moving).sum())
    if hits * 2 <= moving.sum():
        return None
    return (
        f"measured q equals the setpoint on {hits} of {int(moving.sum())} moving rows: a "
        "flexible-joint arm must lag its command"
    )
