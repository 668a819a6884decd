"""The teleop QP's kinematics (shared.robot_description FK and Jacobian) against an
independent implementation: the RPI general-robotics-toolbox (product of exponentials),
built here from the URDF with its own small parser, and against finite differences."""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET

import general_robotics_toolbox as rox
import numpy as np
import pytest

from shared.robot_description import find_baxter_urdf, load_arm

ARM = load_arm()
BASE, TOOL = "base", "left_gripper"
EX, EY, EZ = np.eye(3)


def _vec(text: str | None) -> np.ndarray:
    return np.array([float(v) for v in (text or "0 0 0").split()])


def _origin(joint: ET.Element) -> tuple[np.ndarray, np.ndarray]:
    origin = joint.find("origin")
    xyz = _vec(origin.get("xyz") if origin is not None else None)
    r, p, y = _vec(origin.get("rpy") if origin is not None else None)
    return rox.rot(EZ, y) @ rox.rot(EY, p) @ rox.rot(EX, r), xyz  # URDF: fixed-axis X-Y-Z


def rox_robot_from_urdf(path: str) -> tuple[rox.Robot, list[str]]:
    """Zero-configuration joint axes H and offsets P in the base frame, tool rotation."""
    root = ET.parse(path).getroot()
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    chain, link = [], TOOL
    while link != BASE:
        joint = by_child[link]
        chain.append(joint)
        link = joint.find("parent").get("link")
    chain.reverse()
    R, p = np.eye(3), np.zeros(3)
    H, origins, names = [], [], []
    for joint in chain:
        R_o, p_o = _origin(joint)
        p, R = p + R @ p_o, R @ R_o
        if joint.get("type") == "revolute":
            axis = _vec(joint.find("axis").get("xyz"))
            H.append(R @ axis / np.linalg.norm(axis))
            origins.append(p.copy())
            names.append(joint.get("name"))
    P = [origins[0]] + [b - a for a, b in itertools.pairwise(origins)]
    P.append(p - origins[-1])
    robot = rox.Robot(np.array(H).T, np.array(P).T, np.zeros(len(H)), R_tool=R, p_tool=np.zeros(3))
    return robot, names


@pytest.fixture(scope="module")
def rox_arm() -> rox.Robot:
    robot, names = rox_robot_from_urdf(find_baxter_urdf())
    assert tuple(names) == ARM.joint_names
    return robot


def random_configs(n: int = 25, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(ARM.lower, ARM.upper, size=(n, ARM.dof))


def test_forward_kinematics_matches_rox(rox_arm: rox.Robot) -> None:
    for q in [np.zeros(7), ARM.home, *random_configs()]:
        R, p = ARM.forward_kinematics(q)
        pose = rox.fwdkin(rox_arm, q)
        assert np.allclose(p, pose.p, atol=1e-9), q
        assert np.allclose(R, pose.R, atol=1e-9), q


def test_jacobian_matches_rox(rox_arm: rox.Robot) -> None:
    for q in [ARM.home, *random_configs(seed=1)]:
        assert np.allclose(ARM.jacobian(q), rox.robotjacobian(rox_arm, q), atol=1e-9), q


def test_jacobian_matches_finite_differences() -> None:
    h = 1e-6
    for q in random_configs(10, seed=2):
        J = ARM.jacobian(q)
        R0, _ = ARM.forward_kinematics(q)
        for i in range(ARM.dof):
            dq = np.zeros(7)
            dq[i] = h
            Rp, pp = ARM.forward_kinematics(q + dq)
            Rm, pm = ARM.forward_kinematics(q - dq)
            W = (Rp - Rm) / (2 * h) @ R0.T  # skew(omega) for a unit joint rate
            omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
            assert np.allclose(J[:3, i], omega, atol=1e-6)
            assert np.allclose(J[3:, i], (pp - pm) / (2 * h), atol=1e-6)
