"""A fake Baxter behind Robot Raconteur that behaves like rpiRobotics/baxter_rr_bridge's
`scripts/jointcontroller_host.py` on a real Baxter, for tests.

    python tests/fakes/baxter_rr.py --port 0    # prints "ready rr+tcp://127.0.0.1:PORT?service=Baxter"
    # SIGTERM: prints one JSON line (mode, speed ratios, commands and setpoint changes per arm)

The server, as the real one: the same service definition, left arm first, commands stored
per limb, and two free-running worker threads, each "do the work, then sleep 1 ms until 10 ms
have passed" (so ~10 ms plus sleep overshoot, out of step with each other and with every
client):
- `jointspace_worker` copies the robot's last joint state into `joint_positions`, then into
  `joint_velocities`, element by element and without a lock: a client reading both can get
  two different samples, and the same sample twice;
- `command_worker` sends both limbs' stored setpoints to the robot.
`setControlMode(0)` resets BOTH limbs' setpoints to `joint_positions` (after
`exit_control_mode` on both), `setPositionModeSpeed` clips to [0, 1] and sets BOTH limbs'
ratio, initially Baxter's default 0.3 (baxter_interface `limb.py`).

The robot (a stand-in, not a Baxter model): each joint follows the setpoint the server last
sent as a first-order lag (`--tau` s) whose speed is limited to ratio x the URDF velocity
limit (position mode moves at the speed ratio), settling `--sag` rad below it on s1, e1 and
w1 (an illustrative droop of a compliant arm under gravity: it makes "setpoint reset to the
measured pose" visible). Integrated at ~1 kHz; a joint state is published every 10 ms.

Failing like the real one: SIGUSR1 e-stops the arm (the joints ignore the setpoints and sag;
the server cannot tell), SIGUSR2 releases and re-enables it (the server's command thread then
drives it to the last stored setpoint at the speed ratio, as the real one does); SIGHUP makes
every property read take `--slow-s` (toggles: a slow server); SIGSTOP / SIGKILL from the test
are a silent link drop / a dead server.

`--ideal-timing` replaces the server's timing by none at all (reads return the robot's state
at that instant, setpoints reach the robot when set): the same robot without the server's
threads, to measure what they cost (`flextrack bench bridge`).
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

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from shared.robot_description import load_arm

# The real service definition (jointcontroller_host.py), with `stdver` for today's RR
SERVICE_DEF = """
service BaxterJoint_Interface

stdver 0.9

object Baxter
    property double[] joint_positions
    property double[] joint_velocities
    property double[] joint_torques
    property double[] endeffector_positions
    property double[] endeffector_orientations
    property double[] endeffector_twists
    property double[] endeffector_wrenches
    function void setControlMode(uint8 mode)
    function void setJointCommand(string limb, double[] command)
    function void setPositionModeSpeed(double speed)
    function double[] solveIKfast(double[] positions, double[] quaternions, string limb_choice)
end
"""
# The text the Python 2 server registers (jointcontroller_host.py: `option version 0.4`,
# `end object`, no solveIKfast): `--legacy` serves this one
LEGACY_SERVICE_DEF = (
    SERVICE_DEF.replace("stdver 0.9", "option version 0.4")
    .replace("    function double[] solveIKfast(double[] positions, double[] quaternions, "
             "string limb_choice)\n", "")
    .replace("\nend\n", "\nend object\n")
)  # fmt: skip
LIMBS = {"left": "left", "l": "left", "right": "right", "r": "right"}
SIDE = {"left": slice(0, 7), "right": slice(7, 14)}
GRAVITY_JOINTS = np.array([0, 1, 0, 1, 0, 1, 0] * 2, dtype=bool)  # s1, e1, w1 of each arm


class Robot:
    """The arm hardware behind the server: 14 joints, 100 Hz joint states."""

    def __init__(self, tau: float, sag: float):
        arm = load_arm()
        self.tau = tau
        self.vmax = np.concatenate([arm.velocity_limit] * 2)
        self.sag = np.where(GRAVITY_JOINTS, sag, 0.0)
        home = np.concatenate([arm.home, arm.home * [-1, 1, -1, 1, -1, 1, -1]])  # mirrored
        self.cmd = home.copy()  # what the joint controllers were last sent
        self.q, self.qd = home - self.sag, np.zeros(14)
        self.ratio = np.full(14, 0.3)
        self.joint_state = (self.q.copy(), self.qd.copy())  # the last published message
        self.estopped = False
        self.lock = threading.Lock()
        self.running = True
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        last = next_pub = time.monotonic()
        while self.running:
            time.sleep(0.001)
            now = time.monotonic()
            dt, last = now - last, now
            with self.lock:
                goal = self.q - 10 * self.sag if self.estopped else self.cmd - self.sag
                v = (goal - self.q) / self.tau
                limit = self.ratio * self.vmax
                self.qd = np.clip(v, -limit, limit)
                self.q = self.q + self.qd * dt
                if now >= next_pub:  # the robot's own 100 Hz clock
                    self.joint_state = (self.q.copy(), self.qd.copy())
                    next_pub += 0.01

    def angles(self) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            return self.joint_state

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """The state at this instant (no 100 Hz publishing in between)."""
        with self.lock:
            return self.q.copy(), self.qd.copy()

    def send(self, side: str, command: list[float]) -> None:
        with self.lock:
            self.cmd[SIDE[side]] = command

    def set_ratio(self, side: str, ratio: float) -> None:
        with self.lock:
            self.ratio[SIDE[side]] = ratio


class FakeBaxter:
    def __init__(self, robot: Robot, ideal_timing: bool = False):
        self.robot, self.ideal = robot, ideal_timing
        self._jointpos = [0.0] * 14  # plain lists updated in place, as the real server's
        self._jointvel = [0.0] * 14
        self._zeros = np.zeros(14)
        self._command = {"left": [0.0] * 7, "right": [0.0] * 7}
        self._mode = 0
        self.stats = {"commands": {"left": 0, "right": 0}, "mode_calls": 0, "sent": 0}
        self._read_joint_positions()
        self.setJointCommand("left", self._jointpos[0:7])
        self.setJointCommand("right", self._jointpos[7:14])
        self.stats["commands"] = {"left": 0, "right": 0}
        self.initial = {s: list(c) for s, c in self._command.items()}
        self.moved = {"left": 0.0, "right": 0.0}  # max |setpoint - initial setpoint|, rad
        self.running = True
        self.slow_s = 0.0  # every property read takes this long (SIGHUP: a slow server)
        for worker in (self._jointspace_worker, self._command_worker):
            if not self.ideal:
                threading.Thread(target=worker, daemon=True).start()

    def _read_joint_positions(self) -> None:
        q, _ = self.robot.angles()
        for i in range(14):
            self._jointpos[i] = float(q[i])

    def _read_joint_velocities(self) -> None:
        _, qd = self.robot.angles()
        for i in range(14):
            self._jointvel[i] = float(qd[i])

    def _jointspace_worker(self) -> None:
        while self.running:
            t1 = time.time()
            self._read_joint_positions()
            self._read_joint_velocities()
            while time.time() - t1 < 0.01:
                time.sleep(0.001)

    def _command_worker(self) -> None:
        while self.running:
            t1 = time.time()
            if self._mode == 0:
                for side in ("left", "right"):
                    command = list(self._command[side])
                    self.robot.send(side, command)
                    change = np.max(np.abs(np.subtract(command, self.initial[side])))
                    self.moved[side] = max(self.moved[side], float(change))
                self.stats["sent"] += 1
            while time.time() - t1 < 0.01:
                time.sleep(0.001)

    @property
    def joint_positions(self) -> list[float] | np.ndarray:
        time.sleep(self.slow_s)
        return self.robot.current()[0] if self.ideal else self._jointpos

    @property
    def joint_velocities(self) -> list[float] | np.ndarray:
        return self.robot.current()[1] if self.ideal else self._jointvel

    @property
    def joint_torques(self) -> np.ndarray:
        return self._zeros

    endeffector_positions = endeffector_orientations = joint_torques
    endeffector_twists = endeffector_wrenches = joint_torques

    def setControlMode(self, mode: int) -> None:  # noqa: N802 (the RR interface name)
        if mode not in (0, 1, 2):
            return
        self.stats["mode_calls"] += 1
        if mode == 0:
            q, _ = self.robot.angles()  # exit_control_mode: hold the current angles
            self.robot.send("left", list(q[0:7]))
            self.robot.send("right", list(q[7:14]))
            self.setJointCommand("left", self._jointpos[0:7])
            self.setJointCommand("right", self._jointpos[7:14])
        else:
            self.setJointCommand("left", [0.0] * 7)
            self.setJointCommand("right", [0.0] * 7)
        self._mode = int(mode)

    def setJointCommand(self, limb: str, command) -> None:  # noqa: N802
        limb = limb.lower()
        if limb not in LIMBS:
            return  # the real server ignores unknown limbs silently
        side = LIMBS[limb]
        for i in range(7):  # a short command raises IndexError, as on the real server
            self._command[side][i] = float(command[i])
        self.stats["commands"][side] += 1
        if self.ideal and self._mode == 0 and hasattr(self, "moved"):  # not during __init__
            self.robot.send(side, list(self._command[side]))
            change = np.max(np.abs(np.subtract(self._command[side], self.initial[side])))
            self.moved[side] = max(self.moved[side], float(change))

    def setPositionModeSpeed(self, speed: float) -> None:  # noqa: N802
        speed = min(max(float(speed), 0.0), 1.0)
        self.robot.set_ratio("left", speed)
        self.robot.set_ratio("right", speed)

    def solveIKfast(self, positions, quaternions, limb_choice):  # noqa: N802
        raise RR.OperationFailedException("no IK service in the fake")

    def summary(self) -> dict:
        ratio = self.robot.ratio
        return {
            "mode": self._mode,
            "speed_ratio": {"left": float(ratio[0]), "right": float(ratio[7])},
            "setpoint_moved": self.moved,
            "q": self.robot.q.tolist(),
            **self.stats,
        }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--tau", type=float, default=0.05, help="joint lag time constant, s")
    parser.add_argument("--sag", type=float, default=0.005, help="gravity droop, rad")
    parser.add_argument("--ideal-timing", action="store_true", help="no server threads")
    parser.add_argument("--slow-s", type=float, default=2.0, help="a slow read (SIGHUP), s")
    parser.add_argument("--legacy", action="store_true", help="the Python 2 server's text")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    robot = Robot(args.tau, args.sag)
    baxter = FakeBaxter(robot, args.ideal_timing)
    signal.signal(signal.SIGUSR1, lambda *_: setattr(robot, "estopped", True))
    signal.signal(signal.SIGUSR2, lambda *_: setattr(robot, "estopped", False))
    signal.signal(
        signal.SIGHUP, lambda *_: setattr(baxter, "slow_s", 0.0 if baxter.slow_s else args.slow_s)
    )
    with RR.ServerNodeSetup(f"BaxterJointServer_{os.getpid()}", args.port, argv=[]) as setup:
        node = RR.RobotRaconteurNode.s
        node.RegisterServiceType(LEGACY_SERVICE_DEF if args.legacy else SERVICE_DEF)
        node.RegisterService("Baxter", "BaxterJoint_Interface.Baxter", baxter)
        port = setup.tcp_transport.GetListenPort()
        print(f"ready rr+tcp://127.0.0.1:{port}?service=Baxter", flush=True)
        while not stop.wait(0.2):
            pass
        baxter.running = robot.running = False
        print(json.dumps(baxter.summary()), flush=True)


if __name__ == "__main__":
    main()
