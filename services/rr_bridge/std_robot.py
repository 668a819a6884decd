"""One arm of a Robot Raconteur standard robot (`com.robotraconteur.robotics.robot.Robot`),
driven through the `position_command` wire, as the drivers built on
robotraconteur_abstract_robot expect (e.g. BaxterRobotRaconteurDriver):

- The robot's own `robot_info.joint_info` (names, limits, units) is checked against the
  arm's description (`identity.match_arm`); a 14-joint Baxter driver is accepted and `limb`
  picks its 7 joints; the other arm's joints are sent, every tick, the command they had at
  connect (`joint_position_command` if the driver reports it, else their measured pose).
- Modes change only from `halt` (the drivers refuse anything else); a robot found in
  another mode is refused, since another client may be driving it. A robot that is not
  enabled is enabled when it has the `software_enable` capability, and the bridge waits
  for `ready` before selecting `position_command`.
- Each command carries the `state_seqno` of the state it answers: drivers drop commands
  more than 10 state periods old. A state with the seqno of the previous read is reported
  as not fresh.
- On close the robot is put back in `halt`. The speed ratio is never changed (it does not
  scale `position_command`).
"""

from __future__ import annotations

import contextlib
import logging
import time

import numpy as np

from services.rr_bridge.arm import STD_ROBOT, ArmFault, ArmIdentity, RRConnection, Sample
from services.rr_bridge.identity import ArmMismatch, ReportedJoints, match_arm

log = logging.getLogger("flextrack.rr_bridge")

JOINTS = "com.robotraconteur.robotics.joints"


class StdRobotRRArm:
    def __init__(self, conn: RRConnection, limb: str = "left", timeout: float = 10.0):
        self.conn = conn
        node, obj = conn.node, conn.obj
        try:
            consts = node.GetConstants(STD_ROBOT, obj)
            self._modes = consts["RobotCommandMode"]
            flags, caps = consts["RobotStateFlags"], consts["RobotCapabilities"]
            units = node.GetConstants(JOINTS, obj)["JointPositionUnits"]
            info = obj.robot_info
            reported = _reported(info, conn.url, units)
            desc, self._index = match_arm(reported, limb)
            self._state = obj.robot_state.Connect()
            if not self._state.WaitInValueValid(timeout):
                raise TimeoutError(f"no robot_state within {timeout} s")
            state = self._state.InValue
            n = len(reported.names)
            if len(state.joint_position) != n:
                raise ArmMismatch(
                    f"robot_state has {len(state.joint_position)} joints, robot_info {n}"
                )
            mode = int(state.command_mode)
            if mode not in (self._modes["halt"], self._modes["invalid_state"]):
                name = {v: k for k, v in self._modes.items()}.get(mode, mode)
                raise ArmMismatch(
                    f"robot is in command mode {name!r}: another client may be driving it; "
                    "set it to halt first (flextrack leaves it halted when it exits)"
                )
            need = flags["enabled"] | flags["ready"]
            if int(state.robot_state_flags) & need != need:
                if not int(info.robot_capabilities) & caps["software_enable"]:
                    raise ArmMismatch("robot is not enabled and cannot be enabled remotely")
                log.info("enabling the robot")
                obj.enable()
                self._wait_flags(need, timeout)
            obj.command_mode = self._modes["halt"]  # halt first: the only allowed switch
            obj.command_mode = self._modes["position_command"]
            state = self._wait_mode(self._modes["position_command"], timeout)
            held = np.asarray(state.joint_position_command, dtype=float)
            self._hold = (
                held.copy() if held.shape == (n,) else np.asarray(state.joint_position, float)
            )
            self._command = obj.position_command.Connect()
            self._speed_ratio = float(obj.speed_ratio)
        except ArmMismatch as exc:
            self._release()
            conn.fail(str(exc))
        except Exception as exc:  # RR errors: mode refused, timeouts, missing members
            self._release()
            conn.fail(f"standard robot setup failed: {exc}")
        self.initial_setpoint = self._hold[self._index].copy()
        self._seqno, self._state_seqno, self._last_seqno = 0, 0, None
        others = np.setdiff1d(np.arange(n), self._index)
        self.identity = ArmIdentity(
            desc, f"{STD_ROBOT}.Robot {reported.source} ({n} joints)",
            {"server": "robotraconteur_standard_robot", "device": reported.source,
             "joint_index": self._index.tolist(), "joints_served": n,
             "speed_ratio": self._speed_ratio},
        )  # fmt: skip
        log.info(
            "connected to %s (%s, %s limb = joints %s of %d, other joints held: %s)",
            conn.url, reported.source, limb, self._index.tolist(), n, others.tolist(),
        )  # fmt: skip

    def _wait_mode(self, mode: int, timeout: float):
        """The first state that shows `mode` (the driver publishes it at its next period)."""
        deadline = time.monotonic() + timeout
        while int((state := self._state.InValue).command_mode) != mode:
            if time.monotonic() > deadline:
                raise TimeoutError(f"robot_state not in command mode {mode} after {timeout} s")
            time.sleep(0.005)
        return state

    def _wait_flags(self, need: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while int(self._state.InValue.robot_state_flags) & need != need:
            if time.monotonic() > deadline:
                raise TimeoutError(f"robot not enabled and ready {timeout} s after enable()")
            time.sleep(0.05)

    def read(self) -> Sample:
        state = self._state.InValue
        if int(state.command_mode) != self._modes["position_command"]:
            name = {v: k for k, v in self._modes.items()}.get(int(state.command_mode))
            raise ArmFault(f"robot left position_command (now {name!r}): e-stop, error or disable?")
        seqno = int(state.seqno)
        fresh = seqno != self._last_seqno
        self._last_seqno = self._state_seqno = seqno
        q = np.asarray(state.joint_position, dtype=float)[self._index]
        qd = np.asarray(state.joint_velocity, dtype=float)[self._index]
        return Sample(q.copy(), qd.copy(), fresh)

    def command(self, position: np.ndarray) -> None:
        full = self._hold.copy()  # the other arm keeps the command it had
        full[self._index] = np.asarray(position, dtype=float)
        cmd = self.conn.node.NewStructure(f"{STD_ROBOT}.RobotJointCommand", self.conn.obj)
        self._seqno += 1
        cmd.seqno = self._seqno
        cmd.state_seqno = self._state_seqno  # drivers drop commands > 10 states old
        cmd.command = full
        cmd.units = np.zeros(0, dtype=np.uint8)  # empty: radians, the default
        self._command.OutValue = cmd

    def _release(self) -> None:
        for wire in ("_command", "_state"):
            with contextlib.suppress(Exception):
                getattr(self, wire).Close()

    def close(self) -> None:
        try:
            if self.conn.obj is not None:
                self.conn.obj.command_mode = self._modes["halt"]
                log.info("robot left in halt")
        except Exception as exc:  # the connection may already be gone
            log.warning("could not halt the robot: %s", exc)
        finally:
            self._release()
            self.conn.close()

    def __enter__(self) -> StdRobotRRArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _reported(info, url: str, units: dict) -> ReportedJoints:
    """Joint names and limits (rad, rad/s) from a standard RobotInfo."""
    device = getattr(info, "device_info", None)
    model = getattr(getattr(device, "model", None), "name", "") if device else ""
    maker = getattr(getattr(device, "manufacturer", None), "name", "") if device else ""
    source = f"{url} ({' '.join(s for s in (maker, model) if s) or 'unnamed robot'})"
    joints = list(info.joint_info or [])
    if not joints:
        raise ArmMismatch(f"{source} reports no joint_info")
    ok_units = (units["implicit"], units["radian"])
    bad = [j.joint_identifier.name for j in joints if int(j.default_units) not in ok_units]
    if bad:
        raise ArmMismatch(f"{source}: joints {bad} are not in radians")
    lim = np.array(
        [(j.joint_limits.lower, j.joint_limits.upper, j.joint_limits.velocity) for j in joints]
    )
    names = tuple(str(j.joint_identifier.name) for j in joints)
    return ReportedJoints(source, names, lim[:, 0], lim[:, 1], lim[:, 2])
