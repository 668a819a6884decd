"""The arm behind Robot Raconteur, reduced to what the bridge needs: who it is, read, command.

`connect.connect_arm(url, ...)` connects, picks the adapter from the object it finds and checks the
robot is the arm flextrack is for (`identity.match_arm`), or raises `ArmConnectionError`:

- `BaxterRRArm` (`baxter_rr.py`): the paper's bridge, rpiRobotics/baxter_rr_bridge
  (`BaxterJoint_Interface.Baxter`, 14 joints, left arm first).
- `StdRobotRRArm` (`std_robot.py`): the Robot Raconteur standard robot
  (`com.robotraconteur.robotics.robot.Robot`), e.g. BaxterRobotRaconteurDriver in its
  default 14-joint form or with `--left-arm` / `--right-arm`.

    with connect_arm("rr+tcp://baxter-pc:58654?service=Baxter", limb="left") as arm:
        sample = arm.read()
        arm.command(sample.position)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from shared.errors import FlextrackError
from shared.robot_description import ArmDescription

STD_ROBOT = "com.robotraconteur.robotics.robot"
BAXTER_TYPE = "BaxterJoint_Interface.Baxter"
# Per-call deadline once connected, s: no read or command of a tick waits longer (RR's own
# default is 10-15 s, which stalled the 100 Hz loop that long behind one slow call); a call
# past it raises, and the bridge faults ("link to the robot lost").
CALL_TIMEOUT_S = 0.5
# A standard robot's state wire value older than this raises (InValueLifespan): a link that
# dropped silently is seen in LINK_TIMEOUT_S, not after the TCP receive timeout (~15 s).
LINK_TIMEOUT_S = 0.5
# A robot-side state whose own timestamp has not advanced for this long is stale (ROS down
# behind the driver while its seqno keeps counting): a fault that clears when it moves again.
STALE_STATE_S = 0.25


class ArmConnectionError(FlextrackError, RuntimeError):
    """Cannot connect, or the robot is not one the bridge may drive."""

    exit_code = 2  # a robot that is not the arm (or a bad URL): retrying will not help


class RobotUnreachable(ArmConnectionError):
    """No Robot Raconteur service answered at the URL (after the retries)."""

    exit_code = 4


class RobotBusy(ArmConnectionError):
    """The robot is in use (left in position_command by a client): see --takeover."""

    exit_code = 5


class ArmFault(FlextrackError, RuntimeError):
    """A fault the robot itself reports (e-stop, disabled, error, communication_failure,
    stale state, a mode change): the bridge refuses commands until it clears. Any other
    error from a read is a lost link."""


@dataclass
class Sample:
    """One reading of the arm: positions (rad), velocities (rad/s)."""

    position: np.ndarray
    velocity: np.ndarray
    # False when the server had no new measurement since the previous read (its sampling
    # runs out of step with our tick): the same sample again, one period older
    fresh: bool = True
    # what the robot reports wrong with itself ("" when nothing): e-stop, disabled, error
    fault: str = ""


@dataclass
class ArmIdentity:
    """What the bridge verified about the robot, for `robot/info`."""

    desc: ArmDescription  # the description the robot's report matched
    server: str  # e.g. "baxter_rr_bridge BaxterJoint_Interface.Baxter (14 joints)"
    parameters: dict = field(default_factory=dict)  # str -> number/str/list


class RobotArm(Protocol):
    """What the bridge drives. Positions in rad, velocities in rad/s, one value per joint."""

    identity: ArmIdentity
    # the position-mode speed ratio the arm moves at (0..1]: the bridge scales the velocity
    # limit of its safety filter by it (an arm without it: 1.0)
    speed_scale: float
    # the limb's setpoint when we connected (rad), where the bridge starts holding: not the
    # measured pose, which on a compliant arm under gravity sits below it (holding that
    # would make the arm droop); None: unknown, hold the measured pose
    initial_setpoint: np.ndarray | None

    def read(self) -> Sample: ...

    def command(self, position: np.ndarray) -> None: ...

    def hold(self, position: np.ndarray) -> None:
        """Faulted: keep the robot's stored setpoint at `position` where it can be set."""
        ...

    def recover(self) -> None:
        """After a reported fault cleared: back in position mode (raises while it cannot)."""
        ...

    def close(self) -> None: ...


class RRConnection:
    """A client node and one connected service object; `close()` releases both."""

    def __init__(self, url: str, timeout: float):
        import RobotRaconteur as RR  # noqa: N817 (heavy wheel: imported only when used)

        self.RR = RR
        self.node = RR.RobotRaconteurNode.s
        self.url = url
        # argv=[]: by default RR parses sys.argv, and our --robot is ambiguous to it
        self._setup = RR.ClientNodeSetup(argv=[])
        self.obj = None
        try:
            # s, for every call; the setter multiplies by 1000 into a uint32: pass an int
            self.set_call_timeout(timeout)
            self.obj = self.node.ConnectService(url)
        except Exception as exc:  # RR raises its own exception hierarchy
            self._setup.ReleaseNode()
            # reachable, but no such service (or object): a wrong URL, retrying will not help
            known = type(exc).__name__ in ("ServiceNotFoundException", "ObjectNotFoundException")
            cls = ArmConnectionError if known else RobotUnreachable
            raise cls(
                f"cannot connect to Robot Raconteur service {url!r}: {exc}. "
                "Expected a URL like rr+tcp://host:port?service=Baxter"
            ) from exc

    def set_call_timeout(self, seconds: float) -> None:
        """RR's RequestTimeout, for every later call (its property setter passes a float
        into a uint32 and fails below 1 s; the millisecond setter takes an int)."""
        self.node._SetRequestTimeout(max(1, int(seconds * 1000)))

    def object_type(self) -> str:
        return str(self.node.GetObjectType(self.obj))

    def fail(self, message: str, cls: type[ArmConnectionError] = ArmConnectionError) -> None:
        """Release the connection and raise `cls(url: message)`."""
        self.close()
        raise cls(f"{self.url}: {message}")

    def close(self) -> None:
        try:
            if self.obj is not None:
                self.node.DisconnectService(self.obj)
                self.obj = None
        finally:
            self._setup.ReleaseNode()
