"""The paper's resolved-velocity QP (Section IV-D, eq. (qp)) for human teleoperation.

Each 100 Hz tick solves, over the joint velocity qdot (rad/s) and two scale factors,

    min  ||J qdot - alpha v_d||^2 + eps_r (alpha_r - 1)^2 + eps_p (alpha_p - 1)^2
         + qdot_damping ||qdot||^2
    alpha = diag(alpha_r I3, alpha_p I3),  0 <= alpha_r, alpha_p <= 1
    s.t. lo(q) <= qdot <= hi(q)                       joint limits h_I(q) > 0 and speed limits
         J_omega qdot = omega_ref(q)                  orientation hold h_E(q) = 0 (optional)

J is the 6 x 7 geometric Jacobian at the tool (angular rows first, like v_d = [omega; v]).
alpha_r / alpha_p shrink the angular / linear command when it cannot be met (a limit, a
singularity), keeping its direction instead of distorting it. `qdot_damping` is the one
addition to the paper's cost: a small price on ||qdot||^2 that picks the minimum-norm
solution on the arm's one-dimensional null space and keeps qdot bounded near singularities.

Joint limits, a discrete velocity damper. With margin m and gain k (1/s), per joint:

    lo = max(-s v_max, -k (q - lower - m)),   hi = min(s v_max, k (upper - m - q))

Integrating q' = q + qdot dt with qdot >= lo gives (q' - lower - m) >= (1 - k dt)(q - lower - m),
so with k dt <= 1 a joint that starts inside [lower + m, upper - m] never leaves it, and one
that starts inside the margin is pushed back out. Far from a limit the damper bound exceeds
the speed limit and is inactive; it starts braking (at most k s v_max rad/s^2) within
s v_max / k rad of the margin.

Orientation hold linearises h_E(q) = log(R_hold R(q)^T) = 0: omega_ref = K_o log(R_hold R^T),
clipped in norm, so any drift decays like exp(-K_o t). The angular part of v_d is ignored
while holding.

    arm = load_arm()
    qp = TeleopQp(arm, TeleopConfig())
    qp.problem.problem.is_dpp()               # True: built once, each tick sets parameters
    result = qp.solve(QpState(q=arm.home), v_d=np.array([0, 0, 0, 0.05, 0, 0]))  # m/s along x
    result.status, result.alpha_p, result.qdot  # "ok", ~1.0, rad/s
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from scipy.spatial.transform import Rotation

from services.teleop.config import TeleopConfig
from shared.robot_description import ArmDescription

STATUS_OK = "ok"
STATUS_INFEASIBLE = "infeasible"
STATUS_SOLVER_ERROR = "solver_error"
STATUS_BAD_INPUT = "bad_input"
_INFEASIBLE = {cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE}
_SOLVED = {cp.OPTIMAL, cp.OPTIMAL_INACCURATE}
_BOUND_SLACK = 1e-6  # rad/s a solver may overshoot a bound by before its answer is distrusted


@dataclass(frozen=True)
class QpProblem:
    """The parametrised cvxpy problem, built once; inspect it or set parameters by hand."""

    problem: cp.Problem
    qdot: cp.Variable  # (dof,) rad/s
    alpha_r: cp.Variable  # scale of the angular command, 1
    alpha_p: cp.Variable  # scale of the linear command, 1
    jacobian: cp.Parameter  # (6, dof): angular rows, then linear rows
    v_d: cp.Parameter  # (6,) commanded twist: rad/s, then m/s
    qdot_lower: cp.Parameter  # (dof,) rad/s, damper and speed limit combined
    qdot_upper: cp.Parameter  # (dof,) rad/s
    omega_ref: cp.Parameter | None  # (3,) rad/s, only when holding orientation
    hold_orientation: bool


def build_problem(dof: int, config: TeleopConfig) -> QpProblem:
    """Build the DPP-compliant QP once; `TeleopQp.solve` only updates parameter values."""
    qdot = cp.Variable(dof, name="qdot")
    alpha_r = cp.Variable(name="alpha_r")
    alpha_p = cp.Variable(name="alpha_p")
    J = cp.Parameter((6, dof), name="J")
    v_d = cp.Parameter(6, name="v_d")
    lo = cp.Parameter(dof, name="qdot_lower")
    hi = cp.Parameter(dof, name="qdot_upper")
    # alpha * v_d: a parameter-free variable times a parameter, so still DPP (affine in alpha)
    scaled = cp.hstack([alpha_r * v_d[:3], alpha_p * v_d[3:]])
    cost = (
        cp.sum_squares(J @ qdot - scaled)
        + config.eps_r * cp.square(alpha_r - 1)
        + config.eps_p * cp.square(alpha_p - 1)
        + config.qdot_damping * cp.sum_squares(qdot)
    )
    constraints = [qdot >= lo, qdot <= hi, alpha_r >= 0, alpha_r <= 1, alpha_p >= 0, alpha_p <= 1]
    omega_ref = None
    if config.hold_orientation:
        omega_ref = cp.Parameter(3, name="omega_ref")
        constraints.append(J[:3, :] @ qdot == omega_ref)
    problem = cp.Problem(cp.Minimize(cost), constraints)
    if not problem.is_dpp():  # a construction bug, not a runtime condition
        raise RuntimeError("teleop QP is not DPP: every tick would recompile it")
    return QpProblem(
        problem, qdot, alpha_r, alpha_p, J, v_d, lo, hi, omega_ref, config.hold_orientation
    )


@dataclass(frozen=True)
class QpState:
    """What the QP needs of the arm at one tick."""

    q: np.ndarray  # (dof,) current desired joint position q_d, rad
    hold_rotation: np.ndarray | None = None  # 3x3 tool orientation to hold (base frame)


@dataclass(frozen=True)
class QpResult:
    """One tick's answer. `qdot` is always finite; it is zero unless status == 'ok'."""

    qdot: np.ndarray  # (dof,) rad/s
    alpha_r: float  # angular command scale actually used, 1 = as commanded
    alpha_p: float  # linear command scale actually used
    status: str  # "ok", "infeasible", "solver_error" or "bad_input"
    solve_time_s: float  # wall time of the whole solve call, s
    detail: str = ""  # why, when status is not "ok"


def joint_rate_bounds(
    q: np.ndarray, arm: ArmDescription, config: TeleopConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint qdot bounds (rad/s): velocity damper for the position limits, intersected with
    the scaled speed limits. Always lo <= hi when the joint range exceeds 2 * margin."""
    vmax = config.velocity_scale * arm.velocity_limit
    k, m = config.damper_gain, config.limit_margin
    lo = np.maximum(-vmax, -k * (q - arm.lower - m))
    hi = np.minimum(vmax, k * (arm.upper - m - q))
    # outside the margin the damper pushes back, but never faster than the speed limit
    return np.minimum(lo, vmax), np.maximum(hi, -vmax)


def orientation_error(R_hold: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, base frame) taking R to R_hold: omega along it reduces the error."""
    return Rotation.from_matrix(R_hold @ R.T).as_rotvec()


def orientation_reference(R_hold: np.ndarray, R: np.ndarray, config: TeleopConfig) -> np.ndarray:
    """omega_ref = K_o * orientation error, clipped to max_orientation_correction (rad/s)."""
    omega = config.orientation_gain * orientation_error(R_hold, R)
    norm = float(np.linalg.norm(omega))
    if norm > config.max_orientation_correction:
        omega *= config.max_orientation_correction / norm
    return omega


class TeleopQp:
    """The QP of one arm: `solve(state, v_d)` each tick; `problem` is there to inspect."""

    def __init__(self, arm: ArmDescription, config: TeleopConfig):
        self.arm = arm
        self.config = config
        self.problem = build_problem(arm.dof, config)
        self._solver_opts: dict[str, float] = {"max_iter": config.max_iter}
        if config.time_limit_s is not None:
            self._solver_opts["time_limit"] = config.time_limit_s
        # the first solve compiles the DPP problem (~0.1 s): do it now, not on the first tick
        R, _ = arm.forward_kinematics(arm.home)
        self.solve(QpState(arm.home, R), np.zeros(6))

    def _fail(self, status: str, detail: str, t0: float) -> QpResult:
        return QpResult(np.zeros(self.arm.dof), 0.0, 0.0, status, time.perf_counter() - t0, detail)

    def solve(self, state: QpState, v_d: np.ndarray) -> QpResult:
        """Resolve the commanded twist v_d ([omega rad/s; v m/s], base frame) at state.q."""
        t0 = time.perf_counter()
        q = np.asarray(state.q, dtype=float)
        v = np.asarray(v_d, dtype=float)
        if q.shape != (self.arm.dof,) or not np.all(np.isfinite(q)):
            return self._fail(STATUS_BAD_INPUT, f"q must be {self.arm.dof} finite rad, got {q}", t0)
        if v.shape != (6,) or not np.all(np.isfinite(v)):
            return self._fail(STATUS_BAD_INPUT, f"v_d must be 6 finite values, got {v}", t0)
        p = self.problem
        if p.hold_orientation and state.hold_rotation is None:
            return self._fail(STATUS_BAD_INPUT, "hold_orientation needs state.hold_rotation", t0)
        lo, hi = joint_rate_bounds(q, self.arm, self.config)
        p.jacobian.value = self.arm.jacobian(q)
        p.qdot_lower.value = lo
        p.qdot_upper.value = hi
        if p.omega_ref is not None:
            R, _ = self.arm.forward_kinematics(q)
            p.omega_ref.value = orientation_reference(state.hold_rotation, R, self.config)
            v = np.concatenate([np.zeros(3), v[3:]])  # the held orientation owns omega
        p.v_d.value = v
        try:
            with warnings.catch_warnings():  # "may be inaccurate": the status below says so
                warnings.simplefilter("ignore", UserWarning)
                p.problem.solve(solver=cp.CLARABEL, warm_start=True, **self._solver_opts)
        except (cp.SolverError, ValueError, ArithmeticError) as exc:
            return self._fail(STATUS_SOLVER_ERROR, f"{type(exc).__name__}: {exc}", t0)
        status = p.problem.status
        if status in _INFEASIBLE:
            return self._fail(STATUS_INFEASIBLE, f"solver status {status}", t0)
        qdot = p.qdot.value
        if status not in _SOLVED or qdot is None:
            return self._fail(STATUS_SOLVER_ERROR, f"solver status {status}", t0)
        qdot = np.asarray(qdot, dtype=float).reshape(-1)
        if (
            not np.all(np.isfinite(qdot))
            or np.any(qdot < lo - _BOUND_SLACK)
            or np.any(qdot > hi + _BOUND_SLACK)
        ):
            return self._fail(STATUS_SOLVER_ERROR, f"solver answer violates bounds: {qdot}", t0)
        alpha_r = float(np.clip(p.alpha_r.value, 0.0, 1.0))
        alpha_p = float(np.clip(p.alpha_p.value, 0.0, 1.0))
        return QpResult(
            np.clip(qdot, lo, hi), alpha_r, alpha_p, STATUS_OK, time.perf_counter() - t0
        )


def integrate(q: np.ndarray, qdot: np.ndarray, dt: float, arm: ArmDescription) -> np.ndarray:
    """Next desired setpoint q_d = q + qdot dt (rad), clamped inside [lower, upper]."""
    q_next = np.asarray(q, dtype=float) + dt * np.asarray(qdot, dtype=float)
    return np.clip(q_next, arm.lower, arm.upper)
