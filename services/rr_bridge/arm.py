"""The arm behind Robot Raconteur, reduced to what the bridge needs: read and command.

`connect_arm(url)` picks the adapter from the object it finds:

`BaxterRRArm` speaks the shape of the paper's bridge (rpiRobotics/baxter_rr_bridge,
`jointcontroller_host.py`): service `BaxterJoint_Interface`, object `Baxter`, properties
`joint_positions` / `joint_velocities` (14 values, left arm first), functions
`setControlMode(uint8)` (0 = position), `setJointCommand(string limb, double[] command)`,
`setPositionModeSpeed(double)`. Any object with these members works, whatever its service
name.

`StdRobotRRArm` speaks the Robot Raconteur standard robot
(`com.robotraconteur.robotics.robot.Robot`): `command_mode` set to `position_command`, the
`robot_state` wire read (joint_position, joint_velocity), the `position_command` wire
written (RobotJointCommand with increasing seqno and the state seqno it answers).

    with BaxterRRArm("rr+tcp://baxter-pc:58654?service=Baxter", limb="left") as arm:
        q, qd = arm.read()
        arm.command(q)
"""

from __future__ import annotations

import contextlib
import logging
from typing import Protocol

import numpy as np

log = logging.getLogger("flextrack.rr_bridge")

MODE_POSITION = 0  # baxter_rr_bridge: 0 position, 1 velocity, 2 torque
LIMB_SLICES = {"left": slice(0, 7), "right": slice(7, 14)}
_REQUIRED = ("joint_positions", "joint_velocities", "setControlMode", "setJointCommand")


class RobotArm(Protocol):
    """What the bridge drives. Positions in rad, velocities in rad/s, one value per joint."""

    def read(self) -> tuple[np.ndarray, np.ndarray]: ...

    def command(self, position: np.ndarray) -> None: ...

    def close(self) -> None: ...


class ArmConnectionError(RuntimeError):
    pass


class _RRConnection:
    """A client node and one connected service object; `close()` releases both."""

    def __init__(self, url: str, timeout: float):
        import RobotRaconteur as RR  # noqa: N817 (heavy wheel: imported only when used)

        self.RR = RR
        self.node = RR.RobotRaconteurNode.s
        self.url = url
        # argv=[]: by default RR parses sys.argv, and our --robot is ambiguous to it
        self._setup = RR.ClientNodeSetup(argv=[])
        try:
            # s, for every call; the setter multiplies by 1000 into a uint32: pass an int
            self.node.RequestTimeout = max(1, round(timeout))
            self.obj = self.node.ConnectService(url)
        except Exception as exc:  # RR raises its own exception hierarchy
            self._setup.ReleaseNode()
            raise ArmConnectionError(
                f"cannot connect to Robot Raconteur service {url!r}: {exc}. "
                "Expected a URL like rr+tcp://host:port?service=Baxter"
            ) from exc

    def object_type(self) -> str:
        return str(self.node.GetObjectType(self.obj))

    def close(self) -> None:
        try:
            if self.obj is not None:
                self.node.DisconnectService(self.obj)
                self.obj = None
        finally:
            self._setup.ReleaseNode()


def _fail(conn: _RRConnection, message: str) -> None:
    conn.close()
    raise ArmConnectionError(f"{conn.url}: {message}")


class BaxterRRArm:
    """One limb of a Baxter served by a baxter_rr_bridge-style Robot Raconteur service."""

    def __init__(
        self,
        url: str | _RRConnection,
        limb: str = "left",
        position_mode_speed: float = 1.0,
        timeout: float = 10.0,
    ):
        if limb not in LIMB_SLICES:
            raise ValueError(f"limb must be one of {sorted(LIMB_SLICES)}, got {limb!r}")
        self.conn = url if isinstance(url, _RRConnection) else _RRConnection(url, timeout)
        self.obj, self.limb, self._slice = self.conn.obj, limb, LIMB_SLICES[limb]
        missing = [m for m in _REQUIRED if not hasattr(self.obj, m)]
        if missing:
            _fail(
                self.conn,
                f"object lacks {missing}; expected baxter_rr_bridge's "
                "BaxterJoint_Interface.Baxter (joint_positions, joint_velocities, "
                "setControlMode, setJointCommand, setPositionModeSpeed)",
            )
        q = np.asarray(self.obj.joint_positions, dtype=float)
        if q.shape != (14,):
            _fail(self.conn, f"joint_positions has shape {q.shape}, expected (14,)")
        self.obj.setControlMode(MODE_POSITION)
        if hasattr(self.obj, "setPositionModeSpeed"):
            self.obj.setPositionModeSpeed(float(position_mode_speed))
        log.info("connected to %s (Baxter %s limb, position mode)", self.conn.url, limb)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions (rad) and velocities (rad/s) of this limb."""
        q = np.asarray(self.obj.joint_positions, dtype=float)[self._slice]
        qd = np.asarray(self.obj.joint_velocities, dtype=float)[self._slice]
        return q.copy(), qd.copy()

    def command(self, position: np.ndarray) -> None:
        """Position setpoint for this limb (already safety-filtered by the caller)."""
        self.obj.setJointCommand(self.limb, np.asarray(position, dtype=float))

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> BaxterRRArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


STD_ROBOT = "com.robotraconteur.robotics.robot"


class StdRobotRRArm:
    """An arm served as the Robot Raconteur standard robot, in position_command mode."""

    def __init__(self, url: str | _RRConnection, joints: int = 7, timeout: float = 10.0):
        self.conn = url if isinstance(url, _RRConnection) else _RRConnection(url, timeout)
        node, obj = self.conn.node, self.conn.obj
        try:
            modes = node.GetConstants(STD_ROBOT, obj)["RobotCommandMode"]
            obj.command_mode = modes["halt"]  # drivers only switch modes from halt
            obj.command_mode = modes["position_command"]
            self._state = obj.robot_state.Connect()
            self._command = obj.position_command.Connect()
            if not self._state.WaitInValueValid(timeout):
                raise TimeoutError(f"no robot_state within {timeout} s")
        except ArmConnectionError:
            raise
        except Exception as exc:
            _fail(self.conn, f"standard robot setup failed: {exc}")
        q = np.asarray(self._state.InValue.joint_position, dtype=float)
        if q.shape != (joints,):
            _fail(
                self.conn, f"robot_state.joint_position has shape {q.shape}, expected ({joints},)"
            )
        self._seqno = 0
        log.info("connected to %s (standard robot, position_command mode)", self.conn.url)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        state = self._state.InValue
        self._state_seqno = int(state.seqno)
        q = np.asarray(state.joint_position, dtype=float)
        qd = np.asarray(state.joint_velocity, dtype=float)
        return q.copy(), qd.copy()

    def command(self, position: np.ndarray) -> None:
        cmd = self.conn.node.NewStructure(f"{STD_ROBOT}.RobotJointCommand", self.conn.obj)
        self._seqno += 1
        cmd.seqno = self._seqno
        cmd.state_seqno = getattr(self, "_state_seqno", 0)  # drivers drop stale commands
        cmd.command = np.asarray(position, dtype=float)
        cmd.units = np.zeros(0, dtype=np.uint8)  # empty: radians, the default
        self._command.OutValue = cmd

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the connection may already be gone
            self._command.Close()
            self._state.Close()
        self.conn.close()

    def __enter__(self) -> StdRobotRRArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect_arm(
    url: str, interface: str = "auto", limb: str = "left", position_mode_speed: float = 1.0
) -> BaxterRRArm | StdRobotRRArm:
    """Connect and wrap: "baxter" (baxter_rr_bridge shape), "robot" (standard robot), or
    "auto" (decided by the object's type and members)."""
    if interface not in ("auto", "baxter", "robot"):
        raise ValueError(f"interface must be auto, baxter or robot, got {interface!r}")
    conn = _RRConnection(url, timeout=10.0)
    if interface == "auto":
        is_std = conn.object_type().startswith(STD_ROBOT + ".") or hasattr(conn.obj, "robot_state")
        interface = "robot" if is_std and not hasattr(conn.obj, "setJointCommand") else "baxter"
    if interface == "robot":
        return StdRobotRRArm(conn)
    return BaxterRRArm(conn, limb, position_mode_speed)
