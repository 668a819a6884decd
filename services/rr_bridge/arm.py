"""The arm behind Robot Raconteur, reduced to what the bridge needs: read and command.

`BaxterRRArm` speaks the shape of the paper's bridge (rpiRobotics/baxter_rr_bridge,
`jointcontroller_host.py`): service `BaxterJoint_Interface`, object `Baxter`, properties
`joint_positions` / `joint_velocities` (14 values, left arm first), functions
`setControlMode(uint8)` (0 = position), `setJointCommand(string limb, double[] command)`,
`setPositionModeSpeed(double)`. Any object with these members works, whatever its service
name.

    with BaxterRRArm("rr+tcp://baxter-pc:58654?service=Baxter", limb="left") as arm:
        q, qd = arm.read()
        arm.command(q)
"""

from __future__ import annotations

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


class BaxterRRArm:
    """One limb of a Baxter served by a baxter_rr_bridge-style Robot Raconteur service."""

    def __init__(
        self, url: str, limb: str = "left", position_mode_speed: float = 1.0, timeout: float = 10.0
    ):
        if limb not in LIMB_SLICES:
            raise ValueError(f"limb must be one of {sorted(LIMB_SLICES)}, got {limb!r}")
        import RobotRaconteur as RR  # noqa: N817 (heavy wheel: imported only when used)

        self._RR = RR
        self.node = RR.RobotRaconteurNode.s
        self.url, self.limb, self._slice = url, limb, LIMB_SLICES[limb]
        # argv=[]: by default RR parses sys.argv, and our --robot is ambiguous to it
        self._client_setup = RR.ClientNodeSetup(argv=[])
        try:
            # s, for every call; the setter multiplies by 1000 into a uint32: pass an int
            self.node.RequestTimeout = max(1, round(timeout))
            self.obj = self.node.ConnectService(url)
        except Exception as exc:  # RR raises its own exception hierarchy
            self._client_setup.ReleaseNode()
            raise ArmConnectionError(
                f"cannot connect to Robot Raconteur service {url!r}: {exc}. "
                "Expected a URL like rr+tcp://host:port?service=Baxter"
            ) from exc
        missing = [m for m in _REQUIRED if not hasattr(self.obj, m)]
        if missing:
            self.close()
            raise ArmConnectionError(
                f"{url}: object lacks {missing}; expected baxter_rr_bridge's "
                "BaxterJoint_Interface.Baxter (joint_positions, joint_velocities, "
                "setControlMode, setJointCommand, setPositionModeSpeed)"
            )
        q = np.asarray(self.obj.joint_positions, dtype=float)
        if q.shape != (14,):
            self.close()
            raise ArmConnectionError(f"{url}: joint_positions has shape {q.shape}, expected (14,)")
        self.obj.setControlMode(MODE_POSITION)
        if hasattr(self.obj, "setPositionModeSpeed"):
            self.obj.setPositionModeSpeed(float(position_mode_speed))
        log.info("connected to %s (%s limb, position mode)", url, limb)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions (rad) and velocities (rad/s) of this limb."""
        q = np.asarray(self.obj.joint_positions, dtype=float)[self._slice]
        qd = np.asarray(self.obj.joint_velocities, dtype=float)[self._slice]
        return q.copy(), qd.copy()

    def command(self, position: np.ndarray) -> None:
        """Position setpoint for this limb (already safety-filtered by the caller)."""
        self.obj.setJointCommand(self.limb, np.asarray(position, dtype=float))

    def close(self) -> None:
        try:
            if getattr(self, "obj", None) is not None:
                self.node.DisconnectService(self.obj)
                self.obj = None
        finally:
            self._client_setup.ReleaseNode()

    def __enter__(self) -> BaxterRRArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
