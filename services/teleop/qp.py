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

Two solvers of the same problem: `build_problem` states it in cvxpy, readably (the reference
formulation and the tests' oracle); each 100 Hz tick hands it to Clarabel's own API instead
(`ClarabelDirect`: x = [qdot, alpha_r, alpha_p], P and A with a fixed sparsity pattern built
once), which costs ~0.1 ms where cvxpy's Python layer costs ~3 ms.
tests/test_teleop_qp.py checks both give the same answer on seeded cases, limits active.

    arm = load_arm()
    qp = TeleopQp(arm, TeleopConfig())                  # solver="cvxpy": the reference
    result = qp.solve(QpState(q=arm.home), v_d=np.array([0, 0, 0, 0.05, 0, 0]))  # m/s along x
    result.status, result.alpha_p, result.qdot  # "ok", ~1.0, rad/s
    build_problem(7, TeleopConfig()).problem.is_dpp()  # True: the reference's parameters
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import clarabel
import cvxpy as cp
import numpy as np
from scipy import sparse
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


@dataclass(frozen=True)
class QpData:
    """One tick's numbers, for either solver."""

    jacobian: np.ndarray  # (6, dof)
    v_d: np.ndarray  # (6,) the twist to resolve (angular part zero while holding)
    lower: np.ndarray  # (dof,) rad/s
    upper: np.ndarray  # (dof,) rad/s
    omega_ref: np.ndarray | None  # (3,) rad/s when holding orientation


# (status, x = [qdot, alpha_r, alpha_p] or None, detail): what a solver backend answers
SolverAnswer = tuple[str, np.ndarray | None, str]
_CLARABEL_OK = {clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved}
_CLARABEL_INFEASIBLE = {
    clarabel.SolverStatus.PrimalInfeasible, clarabel.SolverStatus.AlmostPrimalInfeasible,
    clarabel.SolverStatus.DualInfeasible, clarabel.SolverStatus.AlmostDualInfeasible,
}  # fmt: skip


class CvxpyReference:
    """The readable formulation (`build_problem`) solved through cvxpy: the tests' oracle."""

    def __init__(self, dof: int, config: TeleopConfig):
        self.problem = build_problem(dof, config)
        self.options: dict[str, float] = {"max_iter": config.max_iter}
        if config.time_limit_s is not None:
            self.options["time_limit"] = config.time_limit_s

    def solve(self, data: QpData) -> SolverAnswer:
        p = self.problem
        p.jacobian.value, p.v_d.value = data.jacobian, data.v_d
        p.qdot_lower.value, p.qdot_upper.value = data.lower, data.upper
        if p.omega_ref is not None:
            p.omega_ref.value = data.omega_ref
        try:
            with warnings.catch_warnings():  # "may be inaccurate": the status below says so
                warnings.simplefilter("ignore", UserWarning)
                p.problem.solve(solver=cp.CLARABEL, warm_start=True, **self.options)
        except (cp.SolverError, ValueError, ArithmeticError) as exc:
            return STATUS_SOLVER_ERROR, None, f"{type(exc).__name__}: {exc}"
        status = p.problem.status
        if status in _INFEASIBLE:
            return STATUS_INFEASIBLE, None, f"solver status {status}"
        if status not in _SOLVED or p.qdot.value is None:
            return STATUS_SOLVER_ERROR, None, f"solver status {status}"
        x = np.concatenate([np.reshape(p.qdot.value, -1), [p.alpha_r.value, p.alpha_p.value]])
        return STATUS_OK, x.astype(float), ""


class ClarabelDirect:
    """`build_problem`'s QP in Clarabel's standard form, min 1/2 x'Px + c'x s.t. Ax + s = b,
    s in (zero cone for the orientation hold) x (nonnegative cone for the bounds), over
    x = [qdot (dof), alpha_r, alpha_p]. With M = [J, -[v_w; 0], -[0; v_v]] the cost is
    ||M x||^2 + eps_r (alpha_r - 1)^2 + eps_p (alpha_p - 1)^2 + damping ||qdot||^2, so
    P = 2 (M'M + diag(damping, ..., eps_r, eps_p)) and c = -2 [0, ..., eps_r, eps_p].
    The sparsity patterns (dense upper triangle of P; A = [J_w 0; I; -I]) are fixed: each
    tick only fills their values and builds the solver, no modelling layer in between."""

    def __init__(self, dof: int, config: TeleopConfig):
        self.dof, self.n = dof, dof + 2
        n = self.n
        self.hold = config.hold_orientation
        self._diag = np.diag(np.r_[np.full(dof, config.qdot_damping), config.eps_r, config.eps_p])
        self._c = np.r_[np.zeros(dof), -2 * config.eps_r, -2 * config.eps_p]
        # the patterns, built once: each tick writes the values into their `data` in place
        self._P = sparse.csc_matrix(np.triu(np.ones((n, n))))
        self._p_index = (self._P.indices, np.repeat(np.arange(n), np.diff(self._P.indptr)))
        n_eq = 3 if self.hold else 0
        self._A_dense = np.vstack([np.zeros((n_eq, n)), np.eye(n), -np.eye(n)])
        pattern = self._A_dense != 0
        pattern[:n_eq, :dof] = True  # J_w may have any entry nonzero: the pattern holds all
        self._A = sparse.csc_matrix(pattern.astype(float))
        self._a_index = (self._A.indices, np.repeat(np.arange(n), np.diff(self._A.indptr)))
        self._A.data[:] = self._A_dense[self._a_index]
        self._cones = ([clarabel.ZeroConeT(3)] if self.hold else []) + [
            clarabel.NonnegativeConeT(2 * n)
        ]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.presolve_enable = False  # rows are never removed: fixed layout
        self.settings.input_sparse_dropzeros = False  # explicit zeros keep the pattern
        self.settings.max_iter = config.max_iter
        if config.time_limit_s is not None:
            self.settings.time_limit = config.time_limit_s

    def matrices(
        self, data: QpData
    ) -> tuple[sparse.csc_matrix, np.ndarray, sparse.csc_matrix, np.ndarray]:
        """(P, c, A, b) of one tick, in the fixed patterns."""
        dof, n = self.dof, self.n
        M = np.zeros((6, n))
        M[:, :dof] = data.jacobian
        M[:3, dof], M[3:, dof + 1] = -data.v_d[:3], -data.v_d[3:]
        H = 2.0 * (M.T @ M + self._diag)
        self._P.data[:] = H[self._p_index]
        b = np.r_[data.upper, 1.0, 1.0, -data.lower, 0.0, 0.0]
        if self.hold:
            self._A_dense[:3, :dof] = data.jacobian[:3]
            b = np.r_[data.omega_ref, b]
            self._A.data[:] = self._A_dense[self._a_index]
        return self._P, self._c, self._A, b

    def solve(self, data: QpData) -> SolverAnswer:
        try:
            P, c, A, b = self.matrices(data)
            solution = clarabel.DefaultSolver(P, c, A, b, self._cones, self.settings).solve()
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            return STATUS_SOLVER_ERROR, None, f"{type(exc).__name__}: {exc}"
        status = solution.status
        if status in _CLARABEL_INFEASIBLE:
            return STATUS_INFEASIBLE, None, f"solver status infeasible ({status})"
        if status not in _CLARABEL_OK:
            return STATUS_SOLVER_ERROR, None, f"solver status {status}"
        return STATUS_OK, np.asarray(solution.x, dtype=float), ""


SOLVERS = {"clarabel": ClarabelDirect, "cvxpy": CvxpyReference}


class TeleopQp:
    """The QP of one arm: `solve(state, v_d)` each tick. `solver` "clarabel" (Clarabel's own
    API, the 100 Hz path) or "cvxpy" (the reference formulation, for tests and inspection)."""

    def __init__(self, arm: ArmDescription, config: TeleopConfig, solver: str = "clarabel"):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {solver!r}")
        self.arm = arm
        self.config = config
        self.backend = SOLVERS[solver](arm.dof, config)
        self.jacobian: np.ndarray | None = None  # J(q) of the last solve (the controller's)
        # the first solve pays one-time costs (cvxpy compiles its problem, ~0.1 s): now, not
        # on the first tick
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
        if self.config.hold_orientation and state.hold_rotation is None:
            return self._fail(STATUS_BAD_INPUT, "hold_orientation needs state.hold_rotation", t0)
        lo, hi = joint_rate_bounds(q, self.arm, self.config)
        R, _, J = self.arm.kinematics(q)
        self.jacobian = J
        omega_ref = None
        if self.config.hold_orientation:
            omega_ref = orientation_reference(state.hold_rotation, R, self.config)
            v = np.concatenate([np.zeros(3), v[3:]])  # the held orientation owns omega
        status, x, detail = self.backend.solve(QpData(J, v, lo, hi, omega_ref))
        if status != STATUS_OK or x is None:
            return self._fail(status, detail, t0)
        qdot = x[: self.arm.dof]
        if (
            not np.all(np.isfinite(x))
            or np.any(qdot < lo - _BOUND_SLACK)
            or np.any(qdot > hi + _BOUND_SLACK)
        ):
            return self._fail(STATUS_SOLVER_ERROR, f"solver answer violates bounds: {qdot}", t0)
        alpha_r, alpha_p = (float(a) for a in np.clip(x[self.arm.dof :], 0.0, 1.0))
        return QpResult(
            np.clip(qdot, lo, hi), alpha_r, alpha_p, STATUS_OK, time.perf_counter() - t0
        )


def integrate(q: np.ndarray, qdot: np.ndarray, dt: float, arm: ArmDescription) -> np.ndarray:
    """Next desired setpoint q_d = q + qdot dt (rad), clamped inside [lower, upper]."""
    q_next = np.asarray(q, dtype=float) + dt * np.asarray(qdot, dtype=float)
    return np.clip(q_next, arm.lower, arm.upper)
