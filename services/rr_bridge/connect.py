"""Connecting to a robot behind Robot Raconteur: which wrapper (arm.py's `RobotArm`) fits it.

Above arm.py, baxter_rr.py and std_robot.py (both build on arm.py), so none of them imports
another behind a function: the choice of wrapper lives here alone.
"""

from __future__ import annotations

from services.rr_bridge.arm import STD_ROBOT, RobotArm, RRConnection
from services.rr_bridge.baxter_rr import BaxterRRArm
from services.rr_bridge.std_robot import StdRobotRRArm


def connect_arm(
    url: str,
    interface: str = "auto",
    limb: str = "left",
    position_mode_speed: float | None = 1.0,
    restore_position_speed: float = 0.3,
    set_position_mode: bool = False,
    timeout: float = 10.0,
    takeover: bool = False,
    driver_speed_ratio: float = 0.3,
) -> RobotArm:
    """Connect and wrap: "baxter" (baxter_rr_bridge shape), "robot" (standard robot), or
    "auto" (decided by the object's type). The speed options are baxter_rr_bridge's (see
    `BaxterRRArm`); the standard robot's speed ratio is never changed. `takeover`: a
    standard robot left in a command mode by a client that died is halted and taken
    (without it, RobotBusy says to use --takeover)."""
    if interface not in ("auto", "baxter", "robot"):
        raise ValueError(f"interface must be auto, baxter or robot, got {interface!r}")
    conn = RRConnection(url, timeout)
    if interface == "auto":
        interface = "robot" if conn.object_type().startswith(STD_ROBOT + ".") else "baxter"
    if interface == "robot":
        return StdRobotRRArm(conn, limb, timeout, takeover, driver_speed_ratio)
    return BaxterRRArm(conn, limb, position_mode_speed, restore_position_speed, set_position_mode)
