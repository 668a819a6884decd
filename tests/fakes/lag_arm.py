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

    def read(self) -> Sample:
        self._reads = getattr(self, "_reads", 0) + 1
        if self.stale_every and self._reads % self.stale_every == 0 and hasattr(self, "_last"):
            return Sample(*self._last, fresh=False)
        self._last = (self.q.copy(), self.qd.copy())
        return Sample(self.q.copy(), self.qd.copy())

    def command(self, position: np.ndarray) -> None:
        self.commands.append(position.copy())
        new = self.q + self.alpha * (position - self.q)
        self.qd, self.q = (new - self.q) / 0.01, new

    def hold(self, position: np.ndarray) -> None:
        self.command(position)

    def recover(self) -> None:
        pass

    def close(self) -> None:
        pass
