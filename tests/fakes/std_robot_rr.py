"""A fake Robot Raconteur standard robot (`com.robotraconteur.robotics.robot.Robot`) that
behaves like a driver built on johnwason/robotraconteur_abstract_robot_python, e.g.
robotraconteur-contrib/BaxterRobotRaconteurDriver, for tests.

    python tests/fakes/std_robot_rr.py --port 0 --robot baxter    # 14 joints, both arms
    python tests/fakes/std_robot_rr.py --port 0 --robot baxter-right   # like --right-arm
    python tests/fakes/std_robot_rr.py --port 0 --robot sawyer    # a 7-joint non-Baxter
    # prints "ready rr+tcp://127.0.0.1:PORT?service=robot"; on SIGTERM one JSON line

As `abstract_robot.py`: one loop every 10 ms (`_update_period`) bumps the state seqno, checks
enabled/ready (a robot that is not drops to `invalid_state`), takes the `position_command`
wire's value and drops it if its seqno is older than the last, its `state_seqno` is more
than 10 away from the current one, its length or units are wrong; then broadcasts
`robot_state`. `command_mode` changes only from `halt` and only when ready; `enable()`
takes `--enable-delay` s; `speed_ratio` is 0.1..10. The robot starts disabled, in `halt`.
`robot_info` is the driver's config: the Baxter ones from the URDF (as
BaxterRobotRaconteurDriver's config/*.yml), the Sawyer's from sawyer_description's URDF.

The robot: each joint follows the last accepted command as a first-order lag (`--tau` s),
settling `--sag` rad below it on the gravity-loaded joints; `joint_position_command` is the
last command sent (so a client can keep another arm's command unchanged); `ts` is the time
of the joint sample in the state (TimeSpec3 microseconds).

Failing like the real ones:
- `--empty-position-command`: `joint_position_command` always empty (BaxterRobot.cs);
- `--start-mode invalid_state`: disabled in `invalid_state` (the C# driver when disabled);
  `--start-mode position_command`: enabled and left in position_command by a dead client;
- SIGUSR1: e-stop (flags `estop`, not enabled, mode `invalid_state`, the joints sag and
  ignore commands); SIGUSR2: released and re-enabled (back to `halt` only when a client
  selects it, as the driver);
- SIGHUP: ROS stops behind the driver (toggles): the seqno keeps counting every 10 ms, but
  the joint sample and `ts` stay frozen, and `communication_failure` is NOT set;
- SIGALRM: the operator disables the arm (toggles; again: re-enabled): not enabled, mode
  `invalid_state`, the joints go limp and sag; back to `halt` only when a client selects it;
- SIGWINCH: the driver loses the robot (toggles): `communication_failure` set and the joint
  arrays empty (the bridge once said "robot_state has 0 joints");
- SIGPWR: the robot reports an `error` (toggles; the joints hold);
- SIGSTOP / SIGKILL from the test: a silent link drop / a dead server.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import RobotRaconteur as RR  # noqa: N817 (the library's own convention)
from RobotRaconteurCompanion.InfoParser import InfoParser
from RobotRaconteurCompanion.StdRobDef import RegisterStdRobDefServiceTypes

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from shared.robot_description import load_arm

ROBOT = "com.robotraconteur.robotics.robot"
# sawyer_description sawyer_base.urdf.xacro (right_j0..right_j6: lower, upper, velocity)
SAWYER = [
    (-3.0503, 3.0503, 1.74), (-3.8095, 2.2736, 1.328), (-3.0426, 3.0426, 1.957),
    (-3.0439, 3.0439, 1.957), (-2.9761, 2.9761, 3.485), (-2.9761, 2.9761, 3.485),
    (-4.7124, 4.7124, 4.545),
]  # fmt: skip


def joints_of(robot: str) -> tuple[list[str], np.ndarray, np.ndarray, str]:
    """(names, limits N x 3, home pose, model name) of a fake robot."""
    if robot == "sawyer":
        names = [f"right_j{i}" for i in range(7)]
        return names, np.array(SAWYER), np.array([0, -0.5, 0, 1.0, 0, 0.5, 0.0]), "Sawyer"
    limbs = {"baxter": ("left", "right"), "baxter-left": ("left",), "baxter-right": ("right",)}
    names, limits, home = [], [], []
    for limb in limbs[robot]:
        arm = load_arm(limb=limb)
        names += list(arm.joint_names)
        limits += list(zip(arm.lower, arm.upper, arm.velocity_limit, strict=True))
        home += list(arm.home)
    return names, np.array(limits), np.array(home), "Baxter"


def robot_info_dict(robot: str) -> dict:
    names, limits, _, model = joints_of(robot)
    maker = "Rethink_Robotics"
    return {
        "device_info": {
            "device": {"name": f"fake_{robot}", "uuid": "8a6fc7a1-3f0e-4a8e-9d1c-2b5e6f7a8b9c"},
            "manufacturer": {"name": maker, "uuid": "82d22757-bbfc-44ca-9edb-8824c4a1943e"},
            "model": {"name": model, "uuid": "4e4a8836-48e6-48af-b92d-15eee64fa668"},
        },
        "robot_type": "dual_arm" if len(names) == 14 else "serial",
        "robot_capabilities": ["position_command", "software_enable"],
        "joint_info": [
            {
                "joint_identifier": {"name": n},
                "joint_type": "revolute",
                "default_units": "radian",
                "default_effort_units": "newton_meter",
                "joint_limits": {"lower": lo, "upper": hi, "velocity": v, "effort": 50.0},
                "passive": False,
            }
            for n, (lo, hi, v) in zip(names, limits.tolist(), strict=True)
        ],
    }


class FakeStdRobot:
    def __init__(
        self, node, robot: str, tau: float, sag: float, enable_delay: float,
        empty_command: bool = False,
    ):  # fmt: skip
        self.node, self.tau, self.enable_delay = node, tau, enable_delay
        consts = node.GetConstants(ROBOT)
        self.modes, self.flags = consts["RobotCommandMode"], consts["RobotStateFlags"]
        self._robot_info = InfoParser(node).ParseInfoDict(
            robot_info_dict(robot), f"{ROBOT}.RobotInfo"
        )
        names, _, home, _ = joints_of(robot)
        self.n = len(names)
        gravity = np.array([n.endswith(("_s1", "_e1", "_w1")) for n in names])
        self.sag = np.where(gravity, sag, 0.0)
        self.cmd = home.astype(float)  # the robot holds this until commanded
        self.initial_cmd = self.cmd.copy()
        self.q, self.qd = self.cmd - self.sag, np.zeros(self.n)
        self._mode = self.modes["halt"]
        self._speed_ratio = 1.0
        self.enabled = False
        self.seqno = 0
        self.last_cmd_seqno, self.last_ep = 0, 0
        self.stats = {"commands": 0, "dropped_seqno": 0, "dropped_state_seqno": 0,
                      "dropped_length": 0, "mode_refused": 0, "enable_calls": 0}  # fmt: skip
        self.commanded: list[np.ndarray] = []  # every accepted command
        self.lock = threading.Lock()
        self.running = True
        self.robot_state = self.position_command = None  # wires: set by RR before init
        self.empty_command = empty_command
        self.estop = False
        self.limp = False  # disabled by the operator (SIGALRM): the joints sag
        self.lost = False  # the driver lost the robot (SIGWINCH): communication_failure
        self.error = False  # the robot reports an error (SIGPWR)
        self.frozen = False  # ROS down behind the driver: the joint sample stops
        self.ts_us = int(time.monotonic() * 1e6)
        self.stats["estops"] = 0

    def RRServiceObjectInit(self, _ctx, _path) -> None:  # noqa: N802 (RR hook name)
        self.state_out = RR.WireBroadcaster(self.robot_state)
        self.command_in = RR.WireUnicastReceiver(self.position_command)
        threading.Thread(target=self._loop, daemon=True).start()

    # --- members of com.robotraconteur.robotics.robot.Robot --------------------------------
    @property
    def robot_info(self):
        return self._robot_info

    @property
    def command_mode(self) -> int:
        with self.lock:
            return self._mode

    @command_mode.setter
    def command_mode(self, value: int) -> None:
        with self.lock:
            halt, invalid = self.modes["halt"], self.modes["invalid_state"]
            if self._mode == invalid and value == halt and self.enabled:
                self._mode = halt
                return
            if not self.enabled and value != halt:
                self.stats["mode_refused"] += 1
                raise RR.InvalidOperationException("Cannot set robot command mode in current state")
            if self._mode != halt and value != halt:
                self.stats["mode_refused"] += 1
                raise RR.InvalidOperationException("Must switch to halt before selecting new mode")
            if value not in (halt, self.modes["position_command"]):
                raise RR.InvalidOperationException("fake robot supports halt and position_command")
            self._mode = int(value)

    @property
    def speed_ratio(self) -> float:
        return self._speed_ratio

    @speed_ratio.setter
    def speed_ratio(self, value: float) -> None:
        if value < 0.1 or value > 10:
            raise RR.InvalidArgumentException("Invalid speed_ratio")
        self._speed_ratio = float(value)

    def enable(self) -> None:
        self.stats["enable_calls"] += 1

        def later() -> None:
            time.sleep(self.enable_delay)
            with self.lock:
                self.enabled = True

        threading.Thread(target=later, daemon=True).start()

    def halt(self) -> None:
        with self.lock:
            self._mode = self.modes["halt"]

    # --- the driver loop (abstract_robot._run_timestep) ------------------------------------
    def _loop(self) -> None:
        period, next_wait = 0.01, time.monotonic()
        while self.running:
            self._timestep()
            next_wait += period
            delay = next_wait - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_wait = time.monotonic()

    def _timestep(self) -> None:
        got = self.command_in.TryGetInValue()
        with self.lock:
            self.seqno += 1
            if not self.enabled and self._mode != self.modes["halt"]:
                self._mode = self.modes["invalid_state"]
            if self._mode == self.modes["position_command"] and got[0]:
                self._accept(got[1], got[3])
            if not self.frozen:
                a = 1.0 - np.exp(-0.01 / self.tau)
                goal = self.q - 10 * self.sag if self.estop or self.limp else self.cmd - self.sag
                q_new = self.q + a * (goal - self.q)
                self.qd, self.q = (q_new - self.q) / 0.01, q_new
                self.ts_us = int(time.monotonic() * 1e6)
            state = self.node.NewStructure(f"{ROBOT}.RobotState")
            state.seqno = self.seqno
            state.ts = self._ts()
            state.command_mode = self._mode
            flags = self.flags["enabled"] | self.flags["ready"] if self.enabled else 0
            flags |= self.flags["estop"] if self.estop else 0
            flags |= self.flags["communication_failure"] if self.lost else 0
            flags |= self.flags["error"] if self.error else 0
            state.robot_state_flags = flags
            state.joint_position = np.zeros(0) if self.lost else self.q.copy()
            state.joint_velocity = np.zeros(0) if self.lost else self.qd.copy()
            state.joint_position_command = np.zeros(0) if self.empty_command else self.cmd.copy()
        self.state_out.OutValue = state

    def _ts(self):
        dtype = self.node.GetNamedArrayDType("com.robotraconteur.datetime.TimeSpec3")
        ts = np.zeros((1,), dtype=dtype)
        ts[0]["microseconds"] = self.ts_us
        return ts

    def set_estop(self, on: bool) -> None:
        """The e-stop pressed (drops to invalid_state, disabled) or released + re-enabled."""
        with self.lock:
            self.estop = on
            self.enabled = not on
            self.stats["estops"] += on
            if on:
                self._mode = self.modes["invalid_state"]

    def set_disabled(self, on: bool) -> None:
        """The operator disables the arm (limp, invalid_state), or enables it again."""
        with self.lock:
            self.limp, self.enabled = on, not on
            if on:
                self._mode = self.modes["invalid_state"]

    def _accept(self, cmd, ep: int) -> None:
        if ep != self.last_ep:  # a new client: its seqnos start again
            self.last_ep, self.last_cmd_seqno = ep, 0
        if cmd.seqno == self.last_cmd_seqno:
            return  # the same wire value again: nothing new this period
        if cmd.seqno < self.last_cmd_seqno:
            self.stats["dropped_seqno"] += 1
        elif abs(int(cmd.state_seqno) - self.seqno) > 10:
            self.stats["dropped_state_seqno"] += 1
        elif len(cmd.command) != self.n or len(cmd.units) not in (0, self.n):
            self.stats["dropped_length"] += 1
        else:
            self.last_cmd_seqno = cmd.seqno
            self.cmd = np.asarray(cmd.command, dtype=float).copy()
            self.commanded.append(self.cmd)
            self.stats["commands"] += 1

    def summary(self) -> dict:
        names = {v: k for k, v in self.modes.items()}
        changes = np.abs(np.array(self.commanded) - self.initial_cmd) if self.commanded else None
        return {
            "mode": names.get(self._mode, self._mode),
            "enabled": self.enabled,
            "speed_ratio": self._speed_ratio,
            "q": self.q.tolist(),
            # per joint, the largest |accepted command - the command held at start|, rad
            "command_moved": [] if changes is None else changes.max(axis=0).tolist(),
            **self.stats,
        }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument(
        "--robot", default="baxter", choices=["baxter", "baxter-left", "baxter-right", "sawyer"]
    )
    parser.add_argument("--tau", type=float, default=0.05, help="joint lag time constant, s")
    parser.add_argument("--sag", type=float, default=0.005, help="gravity droop, rad")
    parser.add_argument("--enable-delay", type=float, default=0.2, help="enable() takes, s")
    parser.add_argument("--enabled", action="store_true", help="start enabled")
    parser.add_argument(
        "--start-mode", default="halt", choices=["halt", "invalid_state", "position_command"]
    )
    parser.add_argument("--empty-position-command", action="store_true", help="as the C# driver")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with RR.ServerNodeSetup(f"fake_std_robot_{os.getpid()}", args.port, argv=[]) as setup:
        node = RR.RobotRaconteurNode.s
        RegisterStdRobDefServiceTypes(node)
        robot = FakeStdRobot(
            node, args.robot, args.tau, args.sag, args.enable_delay, args.empty_position_command
        )
        robot.enabled = args.enabled or args.start_mode == "position_command"
        robot._mode = robot.modes[args.start_mode]
        signal.signal(signal.SIGUSR1, lambda *_: robot.set_estop(True))
        signal.signal(signal.SIGUSR2, lambda *_: robot.set_estop(False))
        signal.signal(signal.SIGHUP, lambda *_: setattr(robot, "frozen", not robot.frozen))
        signal.signal(signal.SIGALRM, lambda *_: robot.set_disabled(not robot.limp))
        signal.signal(signal.SIGWINCH, lambda *_: setattr(robot, "lost", not robot.lost))
        signal.signal(signal.SIGPWR, lambda *_: setattr(robot, "error", not robot.error))
        node.RegisterService("robot", f"{ROBOT}.Robot", robot)
        port = setup.tcp_transport.GetListenPort()
        print(f"ready rr+tcp://127.0.0.1:{port}?service=robot", flush=True)
        while not stop.wait(0.2):
            pass
        robot.running = False
        print(json.dumps(robot.summary()), flush=True)


if __name__ == "__main__":
    main()
