"""An in-process `RobotArm` for the bridge's logic: a first-order position servo advanced one
10 ms tick per `command` (no clock, no Robot Raconteur)."""

from __future__ import annotations

import numpy as np

from services.rr_bridge.arm import ArmIdentity, Sample
from shared.robot_description import ArmDescription, load_arm


class LagArm:
    def __init__(self, q0: np.ndarray, tau: float = 0.05, desc: ArmDescription | None = None):
        self.q, self.qd, self.alpha = q0.copy(), np.zeros_like(q0), 0.01 / tau
        self.identity = ArmIdentity(desc or load_arm(), "in-process LagArm")
        self.initial_setpoint: np.ndarray | None = None
        self.commands: list[np.ndarray] = []
        self.stale_every = 0  # >0: every n-th read repeats the previous sample
        # faults, as a real robot shows them: `fail` is raised by read (a lost link), `fault`
        # is what the robot reports (e-stop, disabled), `following` False: an e-stopped arm
        # that baxter_rr cannot report (the servos ignore setpoints; the arm sags)
        self.fail: Exception | None = None
        self.fault = ""
        self.following = True
        self.frozen = False  # True: every read repeats the last sample (a stalled driver that
        # the adapter cannot tell: no stale detection of its own)
        self.recoveries = 0

    def read(self) -> Sample:
        if self.fail is not None:
            raise self.fail
        if self.fault:
            return Sample(self.q.copy(), self.qd.copy(), fault=self.fault)
        if self.frozen and hasattr(self, "_last"):
            return Sample(*self._last, fresh=False)
        self._reads = getattr(self, "_reads", 0) + 1
        if self.stale_every and self._reads % self.stale_every == 0 and hasattr(self, "_last"):
            return Sample(*self._last, fresh=False)
        self._last = (self.q.copy(), self.qd.copy())
        return Sample(self.q.copy(), self.qd.copy())

    def command(self, position: np.ndarray) -> None:
        self.commands.append(position.copy())
        if not self.following:
            position = self.q - 0.02  # sagging, whatever it is told
        new = self.q + self.alpha * (position - self.q)
        self.qd, self.q = (new - self.q) / 0.01, new

    def hold(self, position: np.ndarray) -> None:
        self.command(position)

    def recover(self) -> None:
        self.recoveries += 1

    def close(self) -> None:
        pass
