"""What the teleop run asks of the services, one request each, and the scripted input device.

settle(env, q0)             robot at rest at q0, the teleop integrator restarted there
play_twists(...)            the coordinator as the input device: a script's twists at 100 Hz
teleop_info / teleop_announced / inference_gone / stream_lookahead / robot_mode
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from services.coordinator.clients.live import Live
from shared import keys
from shared.codec import encode
from shared.errors import FlextrackError
from shared.messages import (
    DesiredSetpoint,
    InfoRequest,
    ModelInfo,
    ResetRequest,
    TeleopInfo,
    Twist,
    now,
)
from shared.periodic import run_periodic
from shared.realtime import try_realtime_priority
from shared.robot_endpoint import RATE_HZ
from shared.teleop_script import TwistScript
from shared.transport import discover, request


class NoInverseModel(FlextrackError, RuntimeError):
    """The inference service has no model loaded to stream."""


def robot_mode(env: Live) -> bool:
    """True if the endpoint runs the law itself (RobotInfo.modes has "feedforward")."""
    return "feedforward" in env.robot.info().modes


def stream_lookahead(env: Live, model: str = "inverse") -> int:
    """Ticks between q_d(t) arriving and q_f(t - lookahead) being available (T/2 - 1 for
    T = 50), as the inference service reports it for its loaded `model`."""
    found = env.inference.info().models.get(model)
    if not found:
        raise NoInverseModel(
            "the inference service has no inverse model loaded: run `flextrack train inverse`"
        )
    if "lookahead" in found:
        return int(found["lookahead"])
    return int(found["window"]) // 2 - 1


def settle(env: Live, q0: np.ndarray) -> None:
    """Robot at rest at q0 and the teleop integrator restarted there."""
    env.robot.reset(q0)
    msg = ResetRequest(seq=1, stamp=now(), position=q0)
    request(
        env.node.session,
        keys.teleop_reset(env.robot.robot),
        msg,
        DesiredSetpoint,
        10.0,
        {"J": len(q0)},
    )


def teleop_info(env: Live) -> TeleopInfo:
    """The teleop service's loop counters (keys.teleop_info; the first teleop that answers)."""
    msg = InfoRequest(seq=1, stamp=now())
    return request(env.node.session, keys.teleop_info(env.robot.robot), msg, TeleopInfo, 5.0)


def teleop_announced(env: Live, source: str) -> bool:
    """Is the run's q_d source (any teleop service before the first q_d) still announced?"""
    found = discover(env.node.session, "teleop", env.robot.robot, timeout=0.3)
    return any(s.instance == source for s in found) if source else bool(found)


def inference_gone(env: Live, timeout_s: float = 2.0) -> str | None:
    """None while the inference service answers its info endpoint, else why not."""
    msg = InfoRequest(seq=1, stamp=now())
    try:
        request(env.node.session, keys.inference_info(env.robot.robot), msg, ModelInfo, timeout_s)
    except FlextrackError as exc:
        return str(exc)
    return None


def play_twists(
    session: zenoh.Session,
    robot: str,
    script: TwistScript,
    stop: threading.Event,
    published: list[float],
    rt_priority: int | None = None,
) -> None:
    """The script's twists on keys.teleop_twist at 100 Hz until it ends or `stop` is set;
    `published` receives each one's publication time (time.time())."""
    if rt_priority:
        try_realtime_priority(rt_priority)
    pub = session.declare_publisher(
        keys.teleop_twist(robot), priority=zenoh.Priority.REAL_TIME, express=True
    )

    def work(k: int, _now: float) -> bool:
        sample = script.sample_at(k / RATE_HZ)
        if sample is None:
            return True  # script over: the teleop service sees the input stream lost -> v_d = 0
        published.append(time.time())
        pub.put(encode(Twist(seq=k + 1, stamp=now(), twist=sample[0], deadman=sample[1])))
        return False

    try:
        run_periodic(work, 1.0 / RATE_HZ, stop.is_set)
    finally:
        pub.undeclare()
