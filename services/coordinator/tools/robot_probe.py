"""Probing a robot endpoint from outside: record its JointState stream, stream commands.

Used by the conformance check (conformance.py); callbacks only append, decoding happens in
the caller's thread.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

import numpy as np
import zenoh

from services.coordinator.clients.robot import CommandRefused, RobotClient
from shared import keys
from shared.codec import DecodeError, decode, encode
from shared.messages import JointCommand, JointState
from shared.periodic import run_periodic


class StateRecorder:
    """Every raw JointState sample with its arrival time; decoded on demand (no work in
    the zenoh callback beyond an append)."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._lock = threading.Lock()
        self._raw: list[tuple[float, bytes]] = []
        self._sub = session.declare_subscriber(keys.robot_state(robot), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._raw.append((time.monotonic(), sample.payload.to_bytes()))

    def since(self, t0: float, J: int) -> list[tuple[float, JointState]]:
        with self._lock:
            raw = [(t, b) for t, b in self._raw if t >= t0]
        out = []
        for t, b in raw:
            try:
                out.append((t, decode(b, JointState, {"J": J})))
            except DecodeError:
                continue
        return out

    def latest(self, J: int, timeout: float = 1.0) -> JointState | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            states = self.since(time.monotonic() - 0.5, J)
            if states:
                return states[-1][1]
            time.sleep(0.01)
        return None

    def wait_applied(self, seq: int, J: int, t0: float, timeout: float) -> JointState | None:
        """The first state whose command_seq is `seq`, or None after `timeout` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for _, s in self.since(t0, J):
                if s.command_seq == seq:
                    return s
            time.sleep(0.005)
        return None

    def close(self) -> None:
        self._sub.undeclare()


class Commander:
    """Real-time JointCommand stream at the contract rate, with its own increasing seq,
    as one commander (`client`, with its liveliness token until `close`). It claims the
    lease when it first commands (again every 0.1 s while another client holds it: its
    commands go out unsigned meanwhile, and the robot refuses them); `robot` is the
    RobotClient with the same id and lease, for the lockstep and feedforward calls."""

    def __init__(self, session: zenoh.Session, robot: str, rate_hz: float, name: str = "probe"):
        self.robot = RobotClient(session, robot, name=name)
        self.client = self.robot.client
        self.token = self.robot.lease  # None once closed
        self._next_claim = 0.0
        self.pub = session.declare_publisher(
            keys.robot_command(robot),
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self.period = 1.0 / rate_hz
        self.seq = int(time.time() * 1000)  # fresh and increasing across runs

    def send(self, position: np.ndarray, seq: int | None = None) -> int:
        if seq is None:
            self.seq += 1
            seq = self.seq
        msg = JointCommand(seq=seq, stamp=time.time(), position=position, client=self.client)
        self.pub.put(encode(self.signed(msg)))
        return seq

    def signed(self, msg: Any) -> Any:
        """`msg` signed with our lease token once the robot granted one (claimed here)."""
        lease = self.robot.lease
        if not lease.token and time.monotonic() >= self._next_claim:
            self._next_claim = time.monotonic() + 0.1
            # another client holds it: unsigned (refused) until it goes
            with contextlib.suppress(CommandRefused):
                self.robot.commander_id(wait_s=0.0)
        return msg if msg is None else lease.sign(msg)

    def stream(self, rows: np.ndarray) -> list[int]:
        seqs: list[int] = []

        def work(_k: int, _now: float) -> bool:  # every row once; a stall costs time only
            seqs.append(self.send(rows[len(seqs)]))
            return len(seqs) >= len(rows)

        if len(rows):
            run_periodic(work, self.period, lambda: False)
            time.sleep(self.period)  # the last row gets its period too
        return seqs

    def close(self) -> None:
        """Stop commanding: undeclaring the token frees the robot's lease at once."""
        if self.pub is not None:
            self.pub.undeclare()
            self.pub = None
        if self.token is not None:
            self.robot.close()
            self.token = None
