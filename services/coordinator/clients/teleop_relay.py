"""The teleop run's Zenoh: the q_d -> inference stream -> robot relay, and the robot's states.

    teleop/desired --TeleopRelay--> on_desired(q_d)
    q_d --InferenceStream.put--> stream/<id>/desired
    stream/<id>/feedforward --InferenceStream--> on_feedforward(q_f)
    robot/state --RobotStates--> every JointState, with its arrival time

No polling anywhere: each subscriber has a thread blocked on its channel (`drain`) that wakes
when a sample arrives and runs the handler outside Zenoh's threads; what a handler does with
q_d and q_f (the run) is runs/teleop_compensated.py's. Commands to the robot go through the
`Robot` client (clients/robot.py: send_feedforward, send_command).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from shared import keys
from shared.codec import DecodeError, decode, encode
from shared.messages import FLAG_FAULT, DesiredSetpoint, FeedforwardSample, JointState, StreamSample
from shared.realtime import try_realtime_priority

log = logging.getLogger("flextrack.coordinator")
RING = 1024  # drop-oldest channel depth: a flood never blocks the session's receive path


def drain(
    sub: zenoh.Subscriber,
    handler: Callable[[bytes], None],
    name: str,
    rt_priority: int | None = None,
) -> threading.Thread:
    """A thread blocked in the subscriber's channel: it wakes when a sample arrives (no
    polling) and runs `handler` outside Zenoh's threads. It ends when `sub` is undeclared.
    Only samples put on exactly the subscribed key count: a put on a wildcard expression that
    merely reaches it (flextrack/*/teleop/desired, flextrack/**) is not a setpoint."""
    key = str(sub.key_expr)

    def run() -> None:
        if rt_priority:
            try_realtime_priority(rt_priority)
        for sample in sub:
            if str(sample.key_expr) != key:
                continue
            try:
                handler(sample.payload.to_bytes())
            except DecodeError:
                continue
            except Exception:  # a bug in one sample must not stop the run
                log.exception("teleop loop: handler %s failed", name)

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread


class RobotStates:
    """Every JointState the robot publishes, with its arrival time, and the newest q."""

    def __init__(
        self, session: zenoh.Session, robot: str, joints: int, rt_priority: int | None = None
    ):
        self.position: np.ndarray | None = None
        self.commander = ""  # the robot's command lease holder, as its state says
        self.fault = False  # the newest state flags FLAG_FAULT
        self.log: list[tuple[float, JointState]] = []
        self._dims = {"J": joints}
        self._sub = session.declare_subscriber(
            keys.robot_state(robot), zenoh.handlers.RingChannel(RING)
        )  # drop-oldest: a flood never blocks the session's receive path, as a full FIFO did
        self._thread = drain(self._sub, self._on_state, "teleop-state", rt_priority)

    def _on_state(self, payload: bytes) -> None:
        state = decode(payload, JointState, self._dims)
        self.position, self.commander = state.position, state.commander
        self.fault = bool(state.flags & FLAG_FAULT)
        self.log.append((time.time(), state))

    def close(self) -> None:
        self._sub.undeclare()
        self._thread.join(timeout=1.0)


class InferenceStream:
    """One real-time stream through the inference service: q_d out (`put`, on the stream's
    keys at real-time priority), each q_f back decoded and handed to `on_feedforward` in
    the stream's drain thread."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        stream_id: str,
        joints: int,
        on_feedforward: Callable[[FeedforwardSample], None],
        rt_priority: int | None = None,
        depth: int = RING,
        name: str = "stream-feedforward",
    ):
        self._dims = {"J": joints}
        self._on_feedforward = on_feedforward
        rt = {"priority": zenoh.Priority.REAL_TIME, "express": True}
        self._pub = session.declare_publisher(keys.stream_desired(robot, stream_id), **rt)
        self._sub = session.declare_subscriber(
            keys.stream_feedforward(robot, stream_id), zenoh.handlers.RingChannel(depth)
        )
        self._thread = drain(self._sub, self._feedforward, name, rt_priority)

    def _feedforward(self, payload: bytes) -> None:
        self._on_feedforward(decode(payload, FeedforwardSample, self._dims))

    def put(self, sample: StreamSample) -> None:
        self._pub.put(encode(sample))

    def close(self) -> None:
        self._sub.undeclare()
        self._thread.join(timeout=1.0)
        self._pub.undeclare()


class TeleopRelay:
    """The teleop's q_d in (each decoded and handed to `on_desired` in its drain thread),
    relayed by the run to an `InferenceStream` (`stream`) whose q_f go to `on_feedforward`."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        joints: int,
        stream_id: str,
        on_desired: Callable[[DesiredSetpoint], None],
        on_feedforward: Callable[[FeedforwardSample], None],
        rt_priority: int | None = None,
    ):
        self._dims = {"J": joints}
        self._on_desired = on_desired
        self._stream = InferenceStream(session, robot, stream_id, joints, on_feedforward,
                                       rt_priority, name="teleop-feedforward")  # fmt: skip
        self._sub = session.declare_subscriber(
            keys.teleop_desired(robot), zenoh.handlers.RingChannel(RING)
        )
        self._thread = drain(self._sub, self._desired, "teleop-desired", rt_priority)

    def _desired(self, payload: bytes) -> None:
        self._on_desired(decode(payload, DesiredSetpoint, self._dims))

    def stream(self, sample: StreamSample) -> None:
        self._stream.put(sample)

    def close(self) -> None:
        self._sub.undeclare()
        self._thread.join(timeout=1.0)
        self._stream.close()
