"""One arm of a Robot Raconteur standard robot (`com.robotraconteur.robotics.robot.Robot`),
driven through the `position_command` wire, as the drivers built on
robotraconteur_abstract_robot expect (e.g. BaxterRobotRaconteurDriver):

- The robot's own `robot_info.joint_info` (names, limits, units) is checked against the
  arm's description (`identity.match_arm`); a 14-joint Baxter driver is accepted and `limb`
  picks its 7 joints; the other arm's joints are sent, every tick, the command they had at
  connect (`joint_position_command` if the driver reports it, else their measured pose).
- Modes change only from `halt` (the drivers refuse anything else); a robot found in
  another mode is refused (`RobotBusy`), since another client may be driving it, unless
  `takeover` (a client that died left it in position_command: neither abstract robot does
  anything when its client goes): then it is halted first. A robot that is not enabled
  (the C# driver then reports `invalid_state`) is enabled when it has the
  `software_enable` capability, and the bridge waits for `ready` before selecting
  `position_command`.
- The other arm of a 14-joint driver is sent its `joint_position_command` when that is
  within `OTHER_ARM_JUMP_RAD` of its measured pose, else (the C# driver reports it empty; a
  Python driver's may be a stale last command) its measured pose, checked inside its limits.
- Each command carries the `state_seqno` of the state it answers: drivers drop commands
  more than 10 state periods old. A state is fresh when its seqno moved and its own
  timestamp `ts` moved (the C# driver bumps the seqno every 10 ms whatever ROS sample it
  has).
- Faults, read from every state (`Sample.fault`): any e-stop flag, `error`/`fatal_error`,
  `communication_failure`, not `enabled`/`ready`, a mode other than position_command, and a
  `ts` that has not moved for STALE_STATE_S, and no state for LINK_TIMEOUT_S (a silent link
  drop: the wire value expires, `InValueLifespan`); a closed connection raises (latched).
  `recover()` re-enters position_command once they clear.
- On close the robot is put back in `halt`. The speed ratio is read at connect and reported
  (RobotInfo parameters "speed_ratio"), never changed: it does not scale
  `position_command` on these drivers. What does is Baxter's own position-mode speed ratio,
  which BaxterRobot.cs never sets and RR cannot read: the bridge is told it
  (`driver_speed_ratio`, default Baxter's 0.3), reports it ("position_mode_speed") and
  scales its velocity limit by it (`speed_scale`), so it never asks for more than the arm
  follows.
"""

from __future__ import annotations

import contextlib
import logging
import time

import numpy as np

from services.rr_bridge.arm import (
    CALL_TIMEOUT_S,
    LINK_TIMEOUT_S,
    STD_ROBOT,
    ArmFault,
    ArmIdentity,
    RobotBusy,
    RRConnection,
    Sample,
)
from services.rr_bridge.identity import ArmMismatch, ReportedJoints, match_arm
from shared.robot_endpoint import STALE_STATE_S, StaleWatch

log = logging.getLogger("flextrack.rr_bridge")

JOINTS = "com.robotraconteur.robotics.joints"
OTHER_ARM_JUMP_RAD = 0.1  # a reported command further than this from the measured pose is
# not where the other arm is held now (a stale command): hold it where it is instead
ESTOP_BITS = 0x7FFC  # estop .. estop_other (estop_released 0x8000 is not one)
ERROR_BITS = 0x3  # error, fatal_error
COMMUNICATION_FAILURE = 0x200000


class _Busy(ArmMismatch):
    """The robot is in a command mode: another client may be driving it."""


class StdRobotRRArm:
    def __init__(
        self, conn: RRConnection, limb: str = "left", timeout: float = 10.0,
        takeover: bool = False, driver_speed_ratio: float = 0.3,
    ):  # fmt: skip
        self.conn = conn
        # the arm's real position-mode speed (not readable: BridgeConfig.driver_speed_ratio);
        # the bridge scales its velocity limit by it
        self.speed_scale = float(driver_speed_ratio)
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
            self._take(obj, int(state.command_mode), takeover)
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
            self._hold = _other_arm_hold(state, reported, self._index)
            self._command = obj.position_command.Connect()
            self._speed_ratio = float(obj.speed_ratio)
            self._state.InValueLifespan = LINK_TIMEOUT_S  # older: InValue raises
            conn.set_call_timeout(CALL_TIMEOUT_S)
        except _Busy as exc:
            self._release()
            conn.fail(str(exc), RobotBusy)
        except ArmMismatch as exc:
            self._release()
            conn.fail(str(exc))
        except Exception as exc:  # RR errors: mode refused, timeouts, missing members
            self._release()
            conn.fail(f"standard robot setup failed: {exc}")
        self.initial_setpoint = self._hold[self._index].copy()
        self._n = n  # joints the driver serves
        self._q = np.asarray(state.joint_position, dtype=float)[self._index]  # the last read
        self._seqno, self._state_seqno, self._last_seqno = 0, 0, None
        self._flags = flags
        self._stale = StaleWatch()  # the robot's own timestamp `ts` (shared/robot_endpoint.py)
        self._seqno_moved = time.monotonic()
        self.identity = self._identity(desc, reported, limb)

    def _identity(self, desc, reported, limb: str) -> ArmIdentity:
        """Who answered: the arm's description, the server, the joints this limb serves."""
        n, conn = len(reported.names), self.conn
        others = np.setdiff1d(np.arange(n), self._index)
        identity = ArmIdentity(
            desc, f"{STD_ROBOT}.Robot {reported.source} ({n} joints)",
            {"server": "robotraconteur_standard_robot", "device": reported.source,
             "joint_index": self._index.tolist(), "joints_served": n,
             "speed_ratio": self._speed_ratio,
             # BaxterRobot.cs selects POSITION_MODE and never sets its speed: the arm moves at
             # Baxter's own position-mode ratio (default 0.3, latched), which RR cannot read;
             # speed_ratio above does not scale position_command. The bridge honours the one
             # it is told (--driver-speed-ratio): its velocity limit is scaled by it
             "position_mode_speed": self.speed_scale,
             "position_mode_speed_source": "--driver-speed-ratio (BaxterRobot.cs never sets "
             "it, Robot Raconteur cannot read it; Baxter's default 0.3)"},
        )  # fmt: skip
        log.info(
            "connected to %s (%s, %s limb = joints %s of %d, other joints held: %s)",
            conn.url, reported.source, limb, self._index.tolist(), n, others.tolist(),
        )  # fmt: skip
        return identity

    def _take(self, obj, mode: int, takeover: bool) -> None:
        """A robot found in a command mode: refused (`_Busy`), or halted with `takeover`."""
        if mode in (self._modes["halt"], self._modes["invalid_state"]):
            return
        name = {v: k for k, v in self._modes.items()}.get(mode, mode)
        if not takeover:
            raise _Busy(
                f"robot is in command mode {name!r}: another client may be driving it, or one "
                "that died left it there; if none is, start the bridge with --takeover (it "
                "halts the robot first)"
            )
        log.warning("--takeover: the robot was in %r; halting it", name)
        obj.command_mode = self._modes["halt"]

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

    def _fault(self, state) -> str:
        """What the state says is wrong with the robot ("" when nothing)."""
        bits, f = int(state.robot_state_flags), self._flags
        if bits & ESTOP_BITS:
            return f"robot reports an e-stop (state flags {bits:#x})"
        if bits & ERROR_BITS:
            return f"robot reports an error (state flags {bits:#x})"
        if bits & COMMUNICATION_FAILURE:
            return "robot reports communication_failure (its driver lost the robot)"
        if bits & (f["enabled"] | f["ready"]) != f["enabled"] | f["ready"]:
            return f"robot is not enabled and ready (state flags {bits:#x})"
        mode = int(state.command_mode)
        if mode != self._modes["position_command"]:
            name = {v: k for k, v in self._modes.items()}.get(mode, mode)
            return f"robot left position_command (now {name!r})"
        return ""

    def _ts_fresh(self, state) -> tuple[bool, str]:
        """(the joint sample moved, a stale fault): by the robot's own timestamp `ts`."""
        ts = _microseconds(getattr(state, "ts", None))
        if ts == 0:  # a driver that does not stamp its states: the seqno alone
            return True, ""
        moved, stale = self._stale.observe(ts, time.monotonic())
        return moved, stale and f"{stale} while its seqno counts on (ROS down behind the driver?)"

    def read(self) -> Sample:
        try:
            state = self._state.InValue  # raises when older than LINK_TIMEOUT_S
        except Exception as exc:
            if type(exc).__name__ != "ValueNotSetException":
                raise  # the connection itself is gone: a lost link (latched)
            raise ArmFault(
                f"no robot_state for {LINK_TIMEOUT_S} s: the link is silent (dropped, or the "
                "driver stalled)"
            ) from exc
        seqno, now = int(state.seqno), time.monotonic()
        moved, stale = self._ts_fresh(state)
        if seqno != self._last_seqno:
            self._seqno_moved = now
        elif now - self._seqno_moved > STALE_STATE_S:
            stale = (
                f"no new robot_state for {now - self._seqno_moved:.2f} s: the link is silent "
                "(dropped, or the driver stalled)"
            )
        fresh = seqno != self._last_seqno and moved
        self._last_seqno = self._state_seqno = seqno
        self._mode_now = int(state.command_mode)
        fault = self._fault(state) or stale
        q_all = np.asarray(state.joint_position, dtype=float)
        qd_all = np.asarray(state.joint_velocity, dtype=float)
        if q_all.shape != (self._n,) or qd_all.shape != (self._n,):  # the driver lost the robot
            why = f"robot_state carries {q_all.size} joint values, not {self._n}"
            return Sample(self._q.copy(), np.zeros_like(self._q), False, fault or why)
        self._q = q_all[self._index]
        return Sample(self._q.copy(), qd_all[self._index].copy(), fresh, fault)

    def hold(self, position: np.ndarray) -> None:
        """Faulted: command `position` while the robot still takes commands."""
        if getattr(self, "_mode_now", None) == self._modes["position_command"]:
            self.command(position)

    def recover(self) -> None:
        """Back in position_command after a fault the robot reported has cleared (halt
        first, as the drivers require); raises ArmFault while it cannot."""
        state = self._state.InValue
        if int(state.command_mode) == self._modes["position_command"]:
            return
        try:
            self.conn.obj.command_mode = self._modes["halt"]
            self.conn.obj.command_mode = self._modes["position_command"]
            self._wait_mode(self._modes["position_command"], CALL_TIMEOUT_S)
        except Exception as exc:
            raise ArmFault(f"cannot re-enter position_command yet: {exc}") from exc
        log.warning("robot back in position_command after a fault")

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


def _microseconds(ts) -> int:
    """A TimeSpec3 (a namedarray: numpy record with `microseconds`) as an int; 0 if unset."""
    try:
        return int(np.asarray(ts["microseconds"]).ravel()[0])
    except (TypeError, KeyError, IndexError, ValueError):
        return 0


def _other_arm_hold(state, reported: ReportedJoints, index: np.ndarray) -> np.ndarray:
    """The command every joint gets at connect: this limb's and the other arm's reported
    command when it is where the joint is, else the measured pose (checked in limits)."""
    q = np.asarray(state.joint_position, dtype=float)
    held = np.asarray(state.joint_position_command, dtype=float)
    if held.shape != q.shape:
        log.warning("robot reports no joint_position_command: holding its measured pose")
        held = q.copy()
    far = np.abs(held - q) > OTHER_ARM_JUMP_RAD
    if np.any(far):
        names = [reported.names[i] for i in np.flatnonzero(far)]
        log.warning("joint_position_command of %s is far from the measured pose (stale?): "
                    "holding the measured pose there", names)  # fmt: skip
        held = np.where(far, q, held)
    others = np.setdiff1d(np.arange(len(q)), index)
    if reported.lower is not None and reported.upper is not None:
        lo, hi = np.asarray(reported.lower), np.asarray(reported.upper)
        bad = [reported.names[i] for i in others if not lo[i] - 0.05 <= held[i] <= hi[i] + 0.05]
        if bad:
            raise ArmMismatch(f"the other arm's joints {bad} are outside their limits")
    return held.copy()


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
