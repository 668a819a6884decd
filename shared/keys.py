"""Zenoh key expressions: the one place they are spelled. See docs/protocol.md.

Everything lives under `flextrack/<robot>/...`, so several robots (or several emulator
instances, each with its own robot id) share one Zenoh network without crosstalk.
"""

from __future__ import annotations

import re

PREFIX = "flextrack"
DEFAULT_ROBOT = "baxter"
_ID = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_id(value: str, what: str = "robot id") -> str:
    """Ids become key-expression chunks: no '/', '*', '$', '?', '#' or spaces."""
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must match [A-Za-z0-9_-]+")
    return value


def _k(robot: str, *parts: str) -> str:
    return "/".join((PREFIX, check_id(robot), *parts))


# robot endpoint ------------------------------------------------------------------------------
def robot_command(robot: str) -> str:
    """Pub/sub, client -> robot, 100 Hz, JointCommand (real-time mode)."""
    return _k(robot, "robot", "command")


def robot_feedforward(robot: str) -> str:
    """Pub/sub, client -> robot, 100-200 Hz, FeedforwardCommand (feedforward command mode)."""
    return _k(robot, "robot", "feedforward")


def robot_feedforward_filter(robot: str) -> str:
    """Queryable, FeedforwardFilter -> RobotInfo: the linear q_f the robot plays when the
    learned one is late (feedforward command mode)."""
    return _k(robot, "robot", "feedforward_filter")


def robot_stop(robot: str) -> str:
    """Pub/sub, teleop -> robot, on input stop/resume, StopCommand (overtakes the reference)."""
    return _k(robot, "robot", "stop")


def robot_state(robot: str) -> str:
    """Pub/sub, robot -> clients, 100 Hz, JointState."""
    return _k(robot, "robot", "state")


def robot_step(robot: str) -> str:
    """Queryable, JointCommand -> JointState one tick later (lockstep step mode)."""
    return _k(robot, "robot", "step")


def robot_trajectory(robot: str) -> str:
    """Queryable, TrajectoryRequest -> TrajectoryResponse (lockstep trajectory mode)."""
    return _k(robot, "robot", "trajectory")


def robot_reset(robot: str) -> str:
    """Queryable, ResetRequest -> JointState."""
    return _k(robot, "robot", "reset")


def robot_lease(robot: str) -> str:
    """Queryable, LeaseRequest -> LeaseGrant (the command lease's secret token)."""
    return _k(robot, "robot", "lease")


def robot_info(robot: str) -> str:
    """Queryable, InfoRequest -> RobotInfo."""
    return _k(robot, "robot", "info")


# inference service ----------------------------------------------------------------------------
def inference_filter(robot: str) -> str:
    """Queryable, FilterRequest -> FeedforwardResponse (BRNN over a whole trajectory)."""
    return _k(robot, "inference", "filter")


def inference_linear_filter(robot: str) -> str:
    """Queryable, InfoRequest -> FeedforwardFilter: the loaded linear FIR's taps, for a robot."""
    return _k(robot, "inference", "linear_filter")


def inference_ilc(robot: str) -> str:
    """Queryable, IlcRequest -> FeedforwardResponse (RNN + ILC)."""
    return _k(robot, "inference", "ilc")


def inference_gradient(robot: str) -> str:
    """Queryable, GradientRequest -> FeedforwardResponse (adjoint of the forward model)."""
    return _k(robot, "inference", "gradient")


def inference_fit(robot: str) -> str:
    """Queryable, FitRequest -> FitReply: do the loaded models still fit a run of this robot?"""
    return _k(robot, "inference", "fit")


def ilc_progress(robot: str, request_id: str) -> str:
    """Pub/sub, inference -> client, per ILC iteration, IlcProgress."""
    return _k(robot, "inference", "ilc", "progress", check_id(request_id, "request id"))


def inference_reload(robot: str) -> str:
    """Queryable, ReloadRequest -> ModelInfo."""
    return _k(robot, "inference", "reload")


def inference_info(robot: str) -> str:
    """Queryable, InfoRequest -> ModelInfo."""
    return _k(robot, "inference", "info")


def stream_desired(robot: str, session: str) -> str:
    """Pub/sub, client -> inference, 100 Hz, StreamSample (q_d(t))."""
    return _k(robot, "inference", "stream", check_id(session, "stream session"), "desired")


def stream_feedforward(robot: str, session: str) -> str:
    """Pub/sub, inference -> client, 100 Hz, FeedforwardSample (q_f(t - T/2 + 1))."""
    return _k(robot, "inference", "stream", check_id(session, "stream session"), "feedforward")


def stream_desired_any(robot: str) -> str:
    return _k(robot, "inference", "stream", "*", "desired")


def bench_echo(robot: str, session: str, leg: str) -> str:
    """Pub/sub, bench -> bench (`leg` "ping" or "pong"): the transport floor of `bench
    inference`, a round trip through the router with no service in it."""
    if leg not in ("ping", "pong"):
        raise ValueError(f"leg must be 'ping' or 'pong', got {leg!r}")
    return _k(robot, "bench", check_id(session, "bench session"), leg)


# teleop service -------------------------------------------------------------------------------
def teleop_twist(robot: str) -> str:
    """Pub/sub, input device -> teleop, 100 Hz, Twist."""
    return _k(robot, "teleop", "twist")


def teleop_desired(robot: str) -> str:
    """Pub/sub, teleop -> inference/coordinator, 100 Hz, DesiredSetpoint (q_d)."""
    return _k(robot, "teleop", "desired")


def teleop_reset(robot: str) -> str:
    """Queryable, ResetRequest -> DesiredSetpoint: restart teleop at a pose (default home)."""
    return _k(robot, "teleop", "reset")


def teleop_info(robot: str) -> str:
    """Queryable, InfoRequest -> TeleopInfo: the teleop loop's own counters."""
    return _k(robot, "teleop", "info")


# discovery ------------------------------------------------------------------------------------
def alive(robot: str, service: str, instance: str) -> str:
    """Liveliness token of one running service instance."""
    return _k(robot, "alive", check_id(service, "service"), check_id(instance, "instance"))


def alive_any(service: str = "*", robot: str = "*") -> str:
    robot_part = robot if robot == "*" else check_id(robot)
    return "/".join((PREFIX, robot_part, "alive", service, "*"))


def parse_alive(key: str) -> tuple[str, str, str]:
    """(robot, service, instance) of a liveliness key."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != PREFIX or parts[2] != "alive":
        raise ValueError(f"not a flextrack liveliness key: {key!r}")
    return parts[1], parts[3], parts[4]


ALL = f"{PREFIX}/**"
