"""Jogging as the field expects it (MoveIt Servo): a joint at a time, the tool frame, home.

An input can send, besides a base-frame twist (the QP's job):

- a **joint jog**: one joint velocity per joint (rad/s); q_d integrates it directly, no QP,
  within the velocity scale and the limit margin the QP keeps;
- **home**: every joint toward the home pose, at most the joint-jog speed (held like a key);
- a twist in the **tool frame**: turned into the base frame with the tool orientation of the
  current q_d before the QP sees it.

`JogSample` is the input's sample with those fields; `tool_to_base` and `jog_tick` are the
two steps the teleop service applies around its controller. Pure: no Zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.teleop.config import TeleopConfig
from services.teleop.controller import Tick, TwistSample
from services.teleop.qp import STATUS_OK
from shared.robot_description import ArmDescription

FRAMES = ("base", "tool")
HOME_GAIN = 2.0  # 1/s: the home jog slows down as it arrives (exponential approach)
HOME_TOLERANCE = 1e-3  # rad: home reached, no more motion


@dataclass(frozen=True)
class JogSample(TwistSample):
    """A TwistSample that may be a joint jog, a home move, or a tool-frame twist."""

    joints: np.ndarray | None = None  # (dof,) rad/s: a joint jog (the twist is ignored)
    frame: str = "base"  # the twist's frame: "base" or "tool"
    home: bool = False  # move toward the home pose (the twist and joints are ignored)
    speed: float = 0.2  # rad/s, the home move's peak joint speed


def tool_to_base(sample: TwistSample, arm: ArmDescription, q: np.ndarray) -> TwistSample:
    """A tool-frame twist [omega; v] expressed in the base frame at pose q (rad)."""
    if not isinstance(sample, JogSample) or sample.frame != "tool":
        return sample
    R, _ = arm.forward_kinematics(q)
    tw = np.asarray(sample.twist, float)
    return replace(sample, twist=np.concatenate([R @ tw[:3], R @ tw[3:]]), frame="base")


def jog_velocity(
    sample: JogSample, q: np.ndarray, arm: ArmDescription, config: TeleopConfig
) -> np.ndarray:
    """The joint velocity of a joint jog or home move (rad/s), within the teleop's velocity
    scale and such that one tick never enters the limit margin."""
    if sample.home:
        to_home = arm.home - q
        qdot = np.clip(HOME_GAIN * to_home, -sample.speed, sample.speed)
        qdot[np.abs(to_home) < HOME_TOLERANCE] = 0.0
    else:
        qdot = np.asarray(sample.joints, float)
    cap = config.velocity_scale * arm.velocity_limit
    qdot = np.clip(qdot, -cap, cap)
    low = (arm.lower + config.limit_margin - q) / config.dt
    high = (arm.upper - config.limit_margin - q) / config.dt
    return np.clip(qdot, np.minimum(low, 0.0), np.maximum(high, 0.0))


def is_joint_jog(sample: TwistSample | None, now_s: float, config: TeleopConfig) -> bool:
    """A fresh, deadman-held joint jog or home move (anything else goes to the QP)."""
    return (
        isinstance(sample, JogSample)
        and (sample.home or sample.joints is not None)
        and sample.deadman
        and now_s - sample.time_s <= config.input_timeout_s
    )


def jog_tick(q_d: np.ndarray, sample: JogSample, arm: ArmDescription, config: TeleopConfig) -> Tick:
    """One tick of a joint jog: q_d integrated by the jog velocity (no QP)."""
    if sample.joints is not None and np.shape(sample.joints) != (arm.dof,) and not sample.home:
        zero = np.zeros(arm.dof)
        return Tick(q_d.copy(), zero, np.zeros(6), "bad_input", 0.0, 0.0, 0.0, "joint jog size")
    qdot = jog_velocity(sample, q_d, arm, config)
    if not np.any(qdot):  # home reached (or a joint at its margin): a zero twist, held
        return Tick(q_d.copy(), qdot, np.zeros(6), STATUS_OK, 0.0, 0.0, 0.0, "jog: no motion")
    twist = arm.jacobian(q_d) @ qdot  # what the jog does at the tool, for the screen
    q_next = np.clip(q_d + config.dt * qdot, arm.lower, arm.upper)
    return Tick(q_next, qdot, twist, STATUS_OK, 1.0, 1.0, 0.0, "joint jog", twist)
