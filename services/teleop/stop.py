"""Stop now: when the teleop tells the robot to hold or resume, ahead of the reference (pure).

The robot plays q_d L + D ticks (~290 ms) after the teleop made it, so letting go of a key
would move the arm on for that long (the buffered reference). Instead, the tick the input
stops the teleop sends a StopCommand(hold=True) on keys.robot_stop: the robot stops the arm
from its next tick (shared/feedforward_mode.py). While held, q_d restarts at the held arm's
measured pose (JointState.position of FLAG_STOPPED states, until one shows it at rest), so the
motion that resumes starts where the arm is, not 290 ms of motion further on; the tick motion
resumes it sends hold=False and the robot plays the reference again from the sample sent then.

    gate = StopGate()
    order = gate.tick(moving)          # True: send hold, False: send resume, None: nothing
    gate.input_stopped()               # True: send hold now (the twist arrived still)
    pose = gate.held_pose(state)       # the held arm's pose to restart q_d at (until at rest)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import FLAG_STOPPED, JointState

REPEAT_TICKS = (5, 20)  # the order is sent again this many ticks after it: a lost sample
AT_REST_RAD_S = 0.05  # every joint slower than this: the held arm is at rest (bench stop's)


@dataclass
class StopGate:
    """Per-tick stop/resume orders and the one-time adoption of the robot's held pose."""

    moving: bool = False  # the last tick commanded motion
    stopped: bool = False  # a stop was sent and no motion since
    adopted: bool = False  # q_d already restarted at the held pose of this stop
    since: int = 0  # ticks since the last change
    stops: int = 0  # stops sent (one per release)

    def tick(self, moving: bool) -> bool | None:
        """The order for this tick: True hold, False resume, None nothing new."""
        if moving != self.moving:
            self.moving, self.since = moving, 0
            if moving:
                self.stopped = False
            else:
                self.stopped, self.adopted = True, False
                self.stops += 1
            return not moving
        self.since += 1
        return (not moving) if self.since in REPEAT_TICKS else None

    def input_stopped(self) -> bool:
        """The input went still between ticks (a twist of no held key arrived): True, the
        hold to send at once, if the arm was moving; the next tick then has nothing new.
        Sent from the twist's own thread, this saves the wait for the next tick (0-10 ms)."""
        if not self.moving:
            return False
        self.moving, self.since = False, 0
        self.stopped, self.adopted = True, False
        self.stops += 1
        return True

    def held_pose(self, state: JointState | None) -> np.ndarray | None:
        """Where the robot's held arm is (its measured pose), or None: every held state's
        until one shows the arm at rest (then once more, and no more for this stop). The
        setpoint is no pose to restart at: on a slow servo it runs ahead of the link and
        the stop steps it back over a few ticks (rate limited)."""
        if not self.stopped or self.adopted or state is None or not state.flags & FLAG_STOPPED:
            return None
        pose = np.asarray(state.position, dtype=float)
        speed = np.asarray(state.velocity, dtype=float)
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(speed))):
            return None
        self.adopted = bool(np.max(np.abs(speed), initial=0.0) < AT_REST_RAD_S)
        return pose


def input_still(deadman: bool, twist: np.ndarray, joints: np.ndarray | None, home: bool) -> bool:
    """True for a twist that asks for no motion: the deadman let go, or nothing held."""
    jog = joints is not None and bool(np.any(np.asarray(joints) != 0.0))
    return not deadman or not (home or jog or bool(np.any(np.asarray(twist) != 0.0)))


def commands_motion(status: str, v_d: np.ndarray) -> bool:
    """True when a tick's twist moves the arm (a nonzero v_d the QP accepted)."""
    return status == "ok" and bool(np.any(np.asarray(v_d) != 0.0))
