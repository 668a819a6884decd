"""One limb of a Baxter served by the paper's bridge, rpiRobotics/baxter_rr_bridge
(`scripts/jointcontroller_host.py`): service `BaxterJoint_Interface`, object `Baxter`,
properties `joint_positions` / `joint_velocities` (14 values, left arm first),
`setControlMode(uint8)` (0 position, 1 velocity, 2 torque), `setJointCommand(limb, command)`,
`setPositionModeSpeed(ratio)`.

What that server does, and what this adapter does about it:

- It exposes no joint names or limits: the robot is recognised by its object type and its
  14-value joint vector, and the limb's description is the URDF's (`load_arm(limb=...)`);
  the measured pose must lie inside that arm's limits.
- `setControlMode(0)` resets BOTH arms' setpoints to their measured poses (a second bridge
  on the other arm would reset ours). The server starts in position mode and flextrack never
  leaves it, so the adapter does not call it unless asked (`set_position_mode`).
- `setPositionModeSpeed` sets both arms' speed ratio, and it stays latched after we leave
  (Baxter's default is 0.3, baxter_interface `limb.py`). The server cannot report the ratio,
  so on close the adapter sets `restore_position_speed` (default 0.3).
- Its state thread copies the ROS joint state into `joint_positions`, then
  `joint_velocities`, every ~10 ms without a lock, out of step with our tick: two reads can
  straddle an update, and the same sample can come twice. `read()` re-reads the positions
  after the velocities and takes velocities again if they changed; an unchanged sample is
  reported as not fresh.
- Its command thread forwards the last setpoint every ~10 ms, so after we stop the arm holds
  our last setpoint (halted). It cannot report an e-stop or a disable; after a re-enable it
  drives the arm to the last setpoint at the speed ratio. So while the bridge is faulted
  (shared/robot_endpoint.py; here: an arm that does not follow its setpoint, a lost link)
  `hold` keeps that setpoint at the measured pose: a re-enabled arm stays where it is.
- Each property read is a round trip: after setup every call has CALL_TIMEOUT_S, so one
  slow call faults the bridge instead of stalling the 100 Hz loop for RR's 10 s default.
"""

from __future__ import annotations

import logging

import numpy as np

from services.rr_bridge.arm import BAXTER_TYPE, CALL_TIMEOUT_S, ArmIdentity, RRConnection, Sample
from services.rr_bridge.identity import ArmMismatch, ReportedJoints, match_arm
from shared.robot_description import limb_joints

log = logging.getLogger("flextrack.rr_bridge")

MODE_POSITION = 0
_REQUIRED = (
    "joint_positions", "joint_velocities", "setControlMode", "setJointCommand",
    "setPositionModeSpeed",
)  # fmt: skip
# rad: a Baxter's measured pose may sit this far outside its URDF limits (joint hard stops
# and encoder offsets); anything further out is not this arm, or not this joint order
_LIMIT_SLACK = 0.05


class BaxterRRArm:
    def __init__(
        self,
        conn: RRConnection,
        limb: str = "left",
        position_mode_speed: float | None = 1.0,
        restore_position_speed: float = 0.3,
        set_position_mode: bool = False,
    ):
        self.conn, self.obj, self.limb = conn, conn.obj, limb
        kind = conn.object_type()
        if kind != BAXTER_TYPE:
            conn.fail(
                f"serves a {kind}, not baxter_rr_bridge's {BAXTER_TYPE}: refusing to drive it"
            )
        missing = [m for m in _REQUIRED if not hasattr(self.obj, m)]
        if missing:
            conn.fail(f"{kind} lacks {missing} (baxter_rr_bridge's server has them)")
        q = np.asarray(self.obj.joint_positions, dtype=float)
        if q.shape != (14,):
            conn.fail(f"joint_positions has shape {q.shape}; baxter_rr_bridge serves (14,)")
        names = limb_joints("left") + limb_joints("right")  # its order: readJointPositions
        source = f"{conn.url} ({BAXTER_TYPE}, 14 joints)"
        try:
            desc, self._index = match_arm(ReportedJoints(source, names), limb)
        except ArmMismatch as exc:
            conn.fail(str(exc))
        q_limb = q[self._index]
        outside = [
            f"{n} {v:.3f} not in [{lo:.3f}, {hi:.3f}]"
            for n, v, lo, hi in zip(desc.joint_names, q_limb, desc.lower, desc.upper, strict=True)
            if not lo - _LIMIT_SLACK <= v <= hi + _LIMIT_SLACK
        ]
        if outside:
            conn.fail(
                f"reads a {limb} arm pose outside {desc.robot_model}'s limits "
                f"({'; '.join(outside)}): not a Baxter, or not its joint order; refusing it"
            )
        self.identity = ArmIdentity(
            desc, f"baxter_rr_bridge {BAXTER_TYPE} (14 joints)",
            {"server": "baxter_rr_bridge", "joint_index": self._index.tolist(),
             "position_mode_speed": -1.0 if position_mode_speed is None else position_mode_speed,
             "restore_position_speed": restore_position_speed},
        )  # fmt: skip
        if set_position_mode:
            log.warning("setControlMode(0): both arms' setpoints reset to their measured poses")
            self.obj.setControlMode(MODE_POSITION)
        self._restore = None
        # the ratio the arm moves at (the bridge scales its velocity limit by it); left
        # alone (None): unknown, assumed 1.0 as the ratio the bridge normally sets
        self.speed_scale = 1.0 if position_mode_speed is None else float(position_mode_speed)
        if position_mode_speed is not None:
            self.obj.setPositionModeSpeed(float(position_mode_speed))  # both arms: server-wide
            self._restore = float(restore_position_speed)
        self._last: np.ndarray | None = None
        self.initial_setpoint = None  # the server does not expose its stored setpoint
        conn.set_call_timeout(CALL_TIMEOUT_S)
        log.info("connected to %s (Baxter %s limb, position mode)", conn.url, limb)

    def read(self) -> Sample:
        """The limb's positions and velocities, both from one server sample if possible."""
        q = np.asarray(self.obj.joint_positions, dtype=float)
        qd = np.asarray(self.obj.joint_velocities, dtype=float)
        q2 = np.asarray(self.obj.joint_positions, dtype=float)
        if not np.array_equal(q, q2):  # an update came between: velocities again, after it
            qd = np.asarray(self.obj.joint_velocities, dtype=float)
        q, qd = q2[self._index], qd[self._index]
        fresh = self._last is None or not np.array_equal(q, self._last)
        self._last = q
        return Sample(q.copy(), qd.copy(), fresh)

    def command(self, position: np.ndarray) -> None:
        """Position setpoint for this limb only (already safety-filtered by the caller)."""
        self.obj.setJointCommand(self.limb, np.asarray(position, dtype=float))

    def hold(self, position: np.ndarray) -> None:
        """Faulted: the server's stored setpoint follows the arm (no drive on re-enable)."""
        self.command(position)

    def recover(self) -> None:
        """Nothing to re-enter: the server has no modes the bridge uses."""

    def close(self) -> None:
        try:
            if self._restore is not None and self.conn.obj is not None:
                self.obj.setPositionModeSpeed(self._restore)
                log.info("speed ratio set back to %g (both arms)", self._restore)
        except Exception as exc:  # the connection may already be gone
            log.warning("could not restore the speed ratio: %s", exc)
        finally:
            self.conn.close()

    def __enter__(self) -> BaxterRRArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
