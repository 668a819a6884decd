"""Is the robot behind Robot Raconteur the arm flextrack's models and limits were made for?
Pure: what the robot reported in, the matching `ArmDescription` (and where its joints sit in
the robot's joint vector) out, or `ArmMismatch` naming both.

    reported = ReportedJoints(source="Rethink_Robotics Baxter", names=(...14 names...),
                              lower=..., upper=..., velocity=...)
    desc, index = match_arm(reported, limb="right")   # right arm of a 14-joint driver
    q_right = q_14[index]

The known arms are the Baxter limbs of `shared.robot_description` (the URDF). A robot must
report exactly the limb's joint names, and (when it reports them) the same position and
velocity limits within `LIMIT_TOLERANCE`: a Sawyer, another arm or a Baxter with edited
limits is refused instead of being driven with limits that are not its own. Effort limits are
not compared: the bridge commands positions only, and BaxterRobotRaconteurDriver's own
config gives 100 Nm for s1 where the URDF gives 50.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.errors import FlextrackError
from shared.robot_description import LIMBS, ArmDescription, load_arm

# rad, rad/s: the driver configs and the URDF agree to 1e-11; this only absorbs formatting
LIMIT_TOLERANCE = 1e-4


class ArmMismatch(FlextrackError, RuntimeError):
    """The connected robot is not the arm flextrack's description is for."""


@dataclass(frozen=True)
class ReportedJoints:
    """What a robot says about its joints, in its own joint order (rad, rad/s)."""

    source: str  # who said it, for the error message (e.g. device model and URL)
    names: tuple[str, ...]
    lower: np.ndarray | None = None  # None: the robot does not report limits
    upper: np.ndarray | None = None
    velocity: np.ndarray | None = None


def _short(names: tuple[str, ...]) -> str:
    return f"{len(names)} joints {names[0]}..{names[-1]}" if names else "no joints"


def match_arm(reported: ReportedJoints, limb: str) -> tuple[ArmDescription, np.ndarray]:
    """The description of Baxter's `limb` and the indices of its joints in the reported
    joint vector, if the robot is that arm (alone, or both arms with it among them)."""
    desc = load_arm(limb=limb)
    names = tuple(reported.names)
    expected = f"{desc.robot_model} ({_short(desc.joint_names)})"
    missing = [n for n in desc.joint_names if n not in names]
    if missing:
        other = [m for m in LIMBS if m != limb and set(load_arm(limb=m).joint_names) <= set(names)]
        hint = f" (it serves the {other[0]} arm: use --limb {other[0]})" if other else ""
        raise ArmMismatch(
            f"{reported.source} reports {_short(names)}; flextrack's models and limits are "
            f"for {expected}: refusing to drive it{hint}"
        )
    index = np.array([names.index(n) for n in desc.joint_names])
    problems = []
    for what, values, ours in (
        ("lower", reported.lower, desc.lower),
        ("upper", reported.upper, desc.upper),
        ("velocity", reported.velocity, desc.velocity_limit),
    ):
        if values is None:
            continue
        theirs = np.asarray(values, dtype=float)[index]
        for name, a, b in zip(desc.joint_names, theirs, ours, strict=True):
            if not abs(a - b) <= LIMIT_TOLERANCE:
                problems.append(f"{name} {what} {a:g} (ours {b:g})")
    if problems:
        raise ArmMismatch(
            f"{reported.source} has the joint names of {desc.robot_model} but other limits: "
            f"{'; '.join(problems[:4])}{' ...' if len(problems) > 4 else ''}; flextrack's "
            f"models and limits are for {expected} as in {desc.urdf_path}: refusing to drive it"
        )
    return desc, index
