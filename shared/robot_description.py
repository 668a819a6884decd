"""The Baxter arms, read from the real URDF that `example-robot-data` ships.

Every process that needs to know the robot (the emulator's physics, the teleop QP's
Jacobian, the coordinator's Cartesian study, checkpoint validation) loads it from here, so
there is exactly one source of joint names, limits, masses and kinematics.

    >>> arm = load_arm()
    >>> arm.joint_names[0], arm.lower[1], arm.velocity_limit[6]
    ('left_s0', -2.147, 4.0)
    >>> R, p = arm.forward_kinematics(arm.home)      # tool frame in the base frame, m
    >>> load_arm(limb="right").joint_names[0]         # the right arm, for a bridge to it
    'right_s0'
    >>> J = arm.jacobian(arm.home)                   # 6 x 7: angular rows, then linear

Kinematics are product-of-transforms along the URDF chain (numpy, and numba for the
per-tick `kinematics`/`jacobian`/`forward_kinematics`; no Zenoh, no PyBullet);
`tests/test_robot_description.py` checks them against PyBullet and against the RPI
general-robotics-toolbox.
"""

from __future__ import annotations

import glob
import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np

from shared.errors import FlextrackError

BASE_LINK = "base"
LIMBS = ("left", "right")
_JOINTS = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
ARM_JOINTS = tuple(f"left_{j}" for j in _JOINTS)  # the arm the project's models are made for
TOOL_LINK = "left_gripper"  # Baxter's own "left_endpoint": the gripper tip


def limb_joints(limb: str) -> tuple[str, ...]:
    """Joint names of one Baxter limb, shoulder to wrist."""
    if limb not in LIMBS:
        raise RobotDescriptionError(f"limb must be one of {LIMBS}, got {limb!r}")
    return tuple(f"{limb}_{j}" for j in _JOINTS)


class RobotDescriptionError(FlextrackError, RuntimeError):
    """The URDF is missing or does not describe the arm we expect."""


@dataclass(frozen=True)
class LinkInertial:
    mass: float  # kg
    com_xyz: tuple[float, float, float]  # m, in the link frame
    com_rpy: tuple[float, float, float]  # rad
    inertia: tuple[float, float, float, float, float, float]  # ixx ixy ixz iyy iyz izz, kg m^2


@dataclass(frozen=True)
class ChainJoint:
    """One URDF joint on the path from the base to the tool (fixed or revolute)."""

    name: str
    kind: str  # "revolute" or "fixed"
    parent: str
    child: str
    origin: np.ndarray = field(repr=False)  # 4x4 parent->joint transform
    axis: np.ndarray = field(repr=False)  # unit axis in the joint frame


@dataclass(frozen=True)
class ArmDescription:
    """Kinematics, limits and inertials of one arm. Arrays are indexed like `joint_names`."""

    robot_model: str
    urdf_path: str
    joint_names: tuple[str, ...]
    lower: np.ndarray  # rad
    upper: np.ndarray  # rad
    velocity_limit: np.ndarray  # rad/s
    effort_limit: np.ndarray  # Nm
    chain: tuple[ChainJoint, ...] = field(repr=False)
    inertials: dict[str, LinkInertial] = field(repr=False)
    tool_offset: np.ndarray = field(repr=False)  # 4x4, last arm link -> tool frame

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def home(self) -> np.ndarray:
        """A comfortable, well-conditioned pose away from all limits (rad)."""
        q = np.array([0.0, -0.55, 0.0, 1.28, 0.0, 0.26, 0.0])
        return np.clip(q, self.lower, self.upper)

    def fingerprint(self) -> str:
        """Short hash of everything that defines the arm: checkpoints store and compare it."""
        h = hashlib.sha256()
        h.update(",".join(self.joint_names).encode())
        for a in (self.lower, self.upper, self.velocity_limit, self.effort_limit):
            h.update(np.round(a, 6).tobytes())
        return h.hexdigest()[:16]

    def check_joint_vector(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"expected {self.dof} joint values {self.joint_names}, got {q.shape}")
        return q

    @property
    def _compiled(self) -> _CompiledChain:
        """The chain folded into per-joint constants, built once per arm (kinematics hot path)."""
        chain = self.__dict__.get("_chain_cache")
        if chain is None:
            chain = _CompiledChain.build(self.chain, self.tool_offset)
            object.__setattr__(self, "_chain_cache", chain)  # frozen dataclass: a private cache
        return chain

    def link_transforms(self, q: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Joint frames (4x4, base frame) of the revolute joints, and the tool frame."""
        q = self.check_joint_vector(q)
        T = np.eye(4)
        frames: list[np.ndarray] = []
        i = 0
        for joint in self.chain:
            T = T @ joint.origin
            if joint.kind == "revolute":
                frames.append(T.copy())
                T = T @ _rotation_about(joint.axis, q[i])
                i += 1
        return frames, T @ self.tool_offset

    def forward_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool orientation R (3x3) and position p (m) in the base frame."""
        R, p, _ = self._compiled.frames(self.check_joint_vector(q))
        return R, p

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6 x dof) at the tool point, base frame: rows 0-2 angular
        velocity (rad/s per rad/s), rows 3-5 linear velocity (m/s per rad/s)."""
        return self.kinematics(q)[2]

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, p, J) of the tool at q in one pass: what a 100 Hz controller needs per tick."""
        return self._compiled.frames(self.check_joint_vector(q))

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa's measure sqrt(det(J J^T))."""
        J = self.jacobian(q)
        return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))


@dataclass(frozen=True)
class _CompiledChain:
    """The revolute chain as constants: joint i's frame is the previous joint's rotated frame
    times (R_fix[i], t_fix[i]) (fixed joints folded in), then a rotation about axis[i]
    (Rodrigues: I + sin q K + (1 - cos q) K^2). `frames` is the same product of transforms as
    `link_transforms` in one numba-compiled call (~10 us instead of ~300 us of 4x4 products
    per URDF joint in Python: the teleop QP needs R, p and J every 10 ms tick)."""

    R_fix: np.ndarray  # (dof, 3, 3)
    t_fix: np.ndarray  # (dof, 3) m
    axis: np.ndarray  # (dof, 3) unit, in the joint frame
    K: np.ndarray  # (dof, 3, 3) cross-product matrix of the axis
    K2: np.ndarray  # (dof, 3, 3) K @ K
    tool_rot: np.ndarray  # (3, 3) last joint's rotated frame -> tool
    tool_trans: np.ndarray  # (3,) m

    @classmethod
    def build(cls, chain: tuple[ChainJoint, ...], tool_offset: np.ndarray) -> _CompiledChain:
        R_fix, t_fix, axes = [], [], []
        T = np.eye(4)
        for joint in chain:
            T = T @ joint.origin
            if joint.kind == "revolute":
                R_fix.append(T[:3, :3])
                t_fix.append(T[:3, 3])
                axes.append(joint.axis / np.linalg.norm(joint.axis))
                T = np.eye(4)
        tool = T @ tool_offset
        k = np.array(axes)
        K = np.zeros((len(k), 3, 3))
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
        K -= K.transpose(0, 2, 1)
        rot, trans = np.ascontiguousarray(tool[:3, :3]), np.ascontiguousarray(tool[:3, 3])
        return cls(np.array(R_fix), np.array(t_fix), k, K, K @ K, rot, trans)

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, p, J) of the tool at q, base frame: orientation, position (m) and the
        geometric Jacobian (6 x dof, angular rows first) in one compiled pass."""
        R, p, J = np.empty((3, 3)), np.empty(3), np.empty((6, len(q)))
        constants = (self.R_fix, self.t_fix, self.axis, self.K, self.K2)
        tool = (self.tool_rot, self.tool_trans)
        _chain_kernel()(np.ascontiguousarray(q, dtype=np.float64), *constants, *tool, R, p, J)
        return R, p, J


def _chain_frames(q, R_fix, t_fix, axis, K, K2, tool_rot, tool_trans, R_out, p_out, J):
    """`_CompiledChain.frames` as plain loops, compiled by numba (a tick needs it in ~us)."""
    n = q.shape[0]
    R = np.eye(3)
    p = np.zeros(3)
    o = np.empty((n, 3))
    for i in range(n):
        s, c = np.sin(q[i]), 1.0 - np.cos(q[i])
        p = p + R @ t_fix[i]
        R = R @ R_fix[i]
        o[i] = p
        J[:3, i] = R @ axis[i]  # joint i's axis in the base frame: its rotation keeps it fixed
        R = R @ (np.eye(3) + s * K[i] + c * K2[i])
    R_out[:] = R @ tool_rot
    p_out[:] = p + R @ tool_trans
    for i in range(n):  # linear rows: z_i x (p_tool - o_i)
        z0, z1, z2 = J[0, i], J[1, i], J[2, i]
        d0, d1, d2 = p_out[0] - o[i, 0], p_out[1] - o[i, 1], p_out[2] - o[i, 2]
        J[3, i] = z1 * d2 - z2 * d1
        J[4, i] = z2 * d0 - z0 * d2
        J[5, i] = z0 * d1 - z1 * d0


@cache
def _chain_kernel():
    """numba, imported on first use: processes that only read limits never pay for it."""
    from numba import njit

    return njit(cache=True, nogil=True)(_chain_frames)


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _transform(xyz: tuple[float, ...], rpy: tuple[float, ...]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rpy_matrix(rpy)  # type: ignore[arg-type]
    T[:3, 3] = xyz
    return T


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    return T


def _floats(text: str | None, n: int) -> tuple[float, ...]:
    values = tuple(float(v) for v in (text or " ".join(["0"] * n)).split())
    if len(values) != n:
        raise RobotDescriptionError(f"expected {n} numbers, got {text!r}")
    return values


def find_baxter_urdf() -> str:
    """Path of baxter.urdf inside the installed `example-robot-data` package."""
    import sysconfig

    roots = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    for root in roots:
        pattern = os.path.join(
            root, "cmeel.prefix", "share", "example-robot-data", "robots",
            "baxter_description", "urdf", "baxter.urdf",
        )  # fmt: skip
        hits = glob.glob(pattern)
        if hits:
            return hits[0]
    raise RobotDescriptionError(
        "baxter.urdf not found: install the `example-robot-data` package "
        "(pip install example-robot-data), it ships robots/baxter_description"
    )


def _parse_inertial(link: ET.Element) -> LinkInertial | None:
    inertial = link.find("inertial")
    if inertial is None:
        return None
    origin = inertial.find("origin")
    inertia = inertial.find("inertia")
    mass = inertial.find("mass")
    if inertia is None or mass is None:
        return None
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    return LinkInertial(
        mass=float(mass.get("value", "0")),
        com_xyz=_floats(origin.get("xyz") if origin is not None else None, 3),  # type: ignore[arg-type]
        com_rpy=_floats(origin.get("rpy") if origin is not None else None, 3),  # type: ignore[arg-type]
        inertia=tuple(float(inertia.get(k, "0")) for k in keys),  # type: ignore[arg-type]
    )


@cache
def _chain(
    root: ET.Element, limb: str, path: str
) -> tuple[list[ChainJoint], list[tuple[float, float, float, float]]]:
    """The joints base -> <limb>_gripper in order, and each revolute one's (lower, upper,
    velocity, effort) limits."""
    joints_by_child = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
    path_joints: list[ET.Element] = []
    link_name = f"{limb}_gripper"
    while link_name != BASE_LINK:
        joint = joints_by_child.get(link_name)
        if joint is None:
            raise RobotDescriptionError(f"no joint leads to link {link_name!r} in {path}")
        path_joints.append(joint)
        link_name = joint.find("parent").get("link")  # type: ignore[union-attr]
    path_joints.reverse()
    chain: list[ChainJoint] = []
    limits: list[tuple[float, float, float, float]] = []
    for j in path_joints:
        chain.append(_chain_joint(j))
        if j.get("type") == "revolute":
            lim = j.find("limit")
            if lim is None:
                raise RobotDescriptionError(f"joint {j.get('name')} has no <limit>")
            limits.append(
                tuple(float(lim.get(k, "0")) for k in ("lower", "upper", "velocity", "effort"))
            )  # type: ignore[arg-type]
    return chain, limits


def _chain_joint(j: ET.Element) -> ChainJoint:
    origin = j.find("origin")
    axis = j.find("axis")
    return ChainJoint(
        name=j.get("name", ""),
        kind=j.get("type", "fixed"),
        parent=j.find("parent").get("link"),  # type: ignore[union-attr]
        child=j.find("child").get("link"),  # type: ignore[union-attr]
        origin=_transform(
            _floats(origin.get("xyz") if origin is not None else None, 3),
            _floats(origin.get("rpy") if origin is not None else None, 3),
        ),
        axis=np.array(_floats(axis.get("xyz") if axis is not None else "0 0 1", 3)),
    )


def load_arm(urdf_path: str | None = None, limb: str = "left") -> ArmDescription:
    """Parse the Baxter URDF and extract one arm's chain base -> <limb>_gripper (the left
    arm by default: the arm the emulator, the models and every study use)."""
    expected = limb_joints(limb)
    path = urdf_path or find_baxter_urdf()
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotDescriptionError(f"cannot read URDF {path}: {exc}") from exc
    links = {link.get("name"): link for link in root.findall("link")}
    chain, limits = _chain(root, limb, path)
    names = tuple(j.name for j in chain if j.kind == "revolute")
    if names != expected:
        raise RobotDescriptionError(f"expected joints {expected}, URDF chain has {names}")

    # Trailing fixed joints after the last revolute one become the tool offset.
    last_revolute = max(i for i, j in enumerate(chain) if j.kind == "revolute")
    tool_offset = np.eye(4)
    for j in chain[last_revolute + 1 :]:
        tool_offset = tool_offset @ j.origin
    inertials = {}
    for j in chain:
        inertial = _parse_inertial(links[j.child])
        if inertial is not None:
            inertials[j.child] = inertial

    lim = np.array(limits)
    return ArmDescription(
        robot_model=f"baxter_{limb}_arm",
        urdf_path=str(path),
        joint_names=names,
        lower=lim[:, 0],
        upper=lim[:, 1],
        velocity_limit=lim[:, 2],
        effort_limit=lim[:, 3],
        chain=tuple(chain[: last_revolute + 1]),
        inertials=inertials,
        tool_offset=tool_offset,
    )


def write_reduced_urdf(arm: ArmDescription, out_dir: str | Path) -> Path:
    """A mesh-free URDF of just this arm (fixed base at `base`) for fast PyBullet loading.

    Masses and inertias are the URDF's own; the hand and gripper links, rigidly attached
    to the last wrist link, are kept so their mass loads the wrist. Visuals are plain
    cylinders so `--gui` still shows the arm.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    root = ET.parse(arm.urdf_path).getroot()
    joints_by_child = {j.find("child").get("link"): j for j in root.findall("joint")}  # type: ignore[union-attr]
    links = {link.get("name"): link for link in root.findall("link")}

    keep: list[str] = []
    link_name = TOOL_LINK
    while link_name != BASE_LINK:
        keep.append(link_name)
        link_name = joints_by_child[link_name].find("parent").get("link")  # type: ignore[union-attr]
    keep.append(BASE_LINK)
    keep.reverse()

    robot = ET.Element("robot", name="baxter_left_arm")
    for name in keep:
        src = links[name]
        link = ET.SubElement(robot, "link", name=name)
        inertial = src.find("inertial")
        if inertial is not None and name != BASE_LINK:
            link.append(inertial)
        elif name == BASE_LINK:  # fixed base: a token inertial silences PyBullet's warning
            tiny = ET.SubElement(link, "inertial")
            ET.SubElement(tiny, "mass", value="0.001")
            inertia = {k: "1e-6" if k in ("ixx", "iyy", "izz") else "0"
                       for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}  # fmt: skip
            ET.SubElement(tiny, "inertia", **inertia)
        if name.startswith("left_") and inertial is not None:
            visual = ET.SubElement(link, "visual")
            ET.SubElement(visual, "origin", xyz="0 0 0", rpy="0 0 0")
            geom = ET.SubElement(visual, "geometry")
            ET.SubElement(geom, "cylinder", radius="0.05", length="0.12")
    for name in keep[1:]:
        robot.append(joints_by_child[name])
    text = ET.tostring(robot, encoding="unicode")
    out = out_dir / f"baxter_left_arm_{hashlib.sha1(text.encode()).hexdigest()[:8]}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".{os.getpid()}.tmp")  # per process: emulators start in parallel
        tmp.write_text(text)
        tmp.replace(out)
    return out
