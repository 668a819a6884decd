"""Resolved-velocity QP (services.teleop.qp): tracking, limits, scaling, orientation hold,
failure handling. Behavioural checks at seeded configurations, no magic solver numbers."""

from __future__ import annotations

from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.teleop import qp as qp_module
from services.teleop.config import ConfigError, TeleopConfig
from services.teleop.controller import TeleopController, TwistSample, clip_twist
from services.teleop.qp import (
    STATUS_BAD_INPUT,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SOLVER_ERROR,
    QpState,
    TeleopQp,
    build_problem,
    integrate,
    joint_rate_bounds,
    orientation_error,
)
from shared.robot_description import load_arm

ARM = load_arm()
CFG = TeleopConfig(time_limit_s=None)  # no wall-time cap: results must not depend on load


@pytest.fixture(scope="module")
def qp() -> TeleopQp:
    return TeleopQp(ARM, CFG)


@pytest.fixture(scope="module")
def qp_hold() -> TeleopQp:
    return TeleopQp(ARM, replace(CFG, hold_orientation=True))


def well_conditioned_configs(n: int, seed: int = 0) -> list[np.ndarray]:
    """Seeded configurations well inside the limits and away from singularities."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = ARM.home + rng.uniform(-0.5, 0.5, ARM.dof)
        inside = np.all(q > ARM.lower + 0.3) and np.all(q < ARM.upper - 0.3)
        if inside and ARM.manipulability(q) > 0.03:
            out.append(q)
    return out


def test_reference_problem_is_parametrised_and_inspectable() -> None:
    p = build_problem(ARM.dof, CFG)
    assert p.problem.is_dpp()
    names = {par.name() for par in p.problem.parameters()}
    assert names == {"J", "v_d", "qdot_lower", "qdot_upper"}
    assert p.jacobian.shape == (6, 7) and p.qdot.shape == (7,)
    assert p.omega_ref is None and not p.hold_orientation


def test_tracks_feasible_twist(qp: TeleopQp) -> None:
    rng = np.random.default_rng(1)
    for q in well_conditioned_configs(15):
        v = np.concatenate([rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.02])
        r = qp.solve(QpState(q), v)
        assert r.status == STATUS_OK, r.detail
        assert r.alpha_r > 0.99 and r.alpha_p > 0.99
        achieved = ARM.jacobian(q) @ r.qdot
        assert np.linalg.norm(achieved - v) < 0.02 * np.linalg.norm(v)
        assert r.solve_time_s > 0


def test_scales_infeasible_command_keeping_direction(qp: TeleopQp) -> None:
    q = ARM.home
    v = np.array([0, 0, 0, 1.5, 0.5, -0.5])  # m/s: far beyond what 0.75 rad/s joints give
    r = qp.solve(QpState(q), v)
    assert r.status == STATUS_OK
    assert r.alpha_p < 0.5
    lo, hi = joint_rate_bounds(q, ARM, CFG)
    at_bound = np.isclose(r.qdot, lo, atol=1e-4) | np.isclose(r.qdot, hi, atol=1e-4)
    assert at_bound.any(), "an infeasible command must saturate some joint"
    lin = (ARM.jacobian(q) @ r.qdot)[3:]
    cosine = lin @ v[3:] / (np.linalg.norm(lin) * np.linalg.norm(v[3:]))
    assert cosine > 0.99, "scaling keeps the commanded direction"
    # the scaled command is (almost) met exactly: the error is in alpha, not in direction
    assert np.linalg.norm(lin - r.alpha_p * v[3:]) < 0.05 * np.linalg.norm(lin)


@pytest.mark.parametrize("joint", range(7))
@pytest.mark.parametrize("side", [-1, 1])
def test_never_leaves_joint_limits(joint: int, side: int) -> None:
    """Start 0.1 rad from a limit and push that joint into it for 1.5 s."""
    controller = TeleopController(ARM, CFG)
    q0 = ARM.home.copy()
    q0[joint] = ARM.lower[joint] + 0.1 if side < 0 else ARM.upper[joint] - 0.1
    controller.reset(q0)
    lower, upper = ARM.lower + CFG.limit_margin, ARM.upper - CFG.limit_margin
    reached = []
    for k in range(150):
        J = ARM.jacobian(controller.q_d)
        v = side * J[:, joint] * 0.5  # the twist this joint alone would make, scaled
        tick = controller.step(TwistSample(v, True, k * CFG.dt), k * CFG.dt)
        assert tick.status == STATUS_OK, tick.detail
        assert np.all(np.isfinite(tick.q_d))
        assert np.all(tick.q_d >= lower - 1e-9) and np.all(tick.q_d <= upper + 1e-9)
        reached.append(tick.q_d[joint])
    limit = lower[joint] if side < 0 else upper[joint]
    if (joint, side) == (3, -1):
        # e1 near its lower limit (-0.05 rad) is the straight, singular arm: the other joints
        # produce e1's twist, so the QP moves away from the limit instead; still inside
        return
    assert abs(reached[-1] - limit) < 0.02, "the command did push the joint to its limit"


def test_pushed_back_from_inside_margin() -> None:
    controller = TeleopController(ARM, CFG)
    q0 = ARM.home.copy()
    q0[3] = ARM.lower[3] + 0.005  # inside the 0.02 rad margin
    controller.reset(q0)
    for k in range(150):
        controller.step(TwistSample(np.zeros(6), True, k * CFG.dt), k * CFG.dt)
    assert controller.q_d[3] >= ARM.lower[3] + CFG.limit_margin - 1e-3


def test_rate_bounds_formula() -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        q = rng.uniform(ARM.lower, ARM.upper)
        lo, hi = joint_rate_bounds(q, ARM, CFG)
        assert np.all(lo <= hi)
        vmax = CFG.velocity_scale * ARM.velocity_limit
        assert np.all(np.abs(lo) <= vmax + 1e-12) and np.all(np.abs(hi) <= vmax + 1e-12)
        inside = (q >= ARM.lower + CFG.limit_margin) & (q <= ARM.upper - CFG.limit_margin)
        lo_step, hi_step = q + lo * CFG.dt, q + hi * CFG.dt
        assert np.all(lo_step[inside] >= ARM.lower[inside] + CFG.limit_margin - 1e-12)
        assert np.all(hi_step[inside] <= ARM.upper[inside] - CFG.limit_margin + 1e-12)


def test_holds_orientation_over_long_linear_motion() -> None:
    config = replace(CFG, hold_orientation=True)
    controller = TeleopController(ARM, config)
    R0, p0 = ARM.forward_kinematics(controller.q_d)
    v = np.array([0.5, -0.5, 0.8, -0.02, -0.03, 0.03])  # angular part must be ignored
    for k in range(400):  # 4 s, ~0.22 m
        tick = controller.step(TwistSample(v, True, k * config.dt), k * config.dt)
        assert tick.status == STATUS_OK, tick.detail
    R, p = ARM.forward_kinematics(controller.q_d)
    assert np.linalg.norm(p - p0) > 0.15, "the tool did travel"
    assert np.linalg.norm(orientation_error(R0, R)) < 2e-3


def test_orientation_hold_corrects_an_offset(qp_hold: TeleopQp) -> None:
    q = ARM.home.copy()
    R, _ = ARM.forward_kinematics(q)
    R_hold = Rotation.from_rotvec([0.05, -0.05, 0.05]).as_matrix() @ R
    start_error = np.linalg.norm(orientation_error(R_hold, R))
    for _ in range(200):  # 2 s at K_o = 5/s: the error should shrink by ~e^-10
        r = qp_hold.solve(QpState(q, R_hold), np.zeros(6))
        assert r.status == STATUS_OK
        q = integrate(q, r.qdot, CFG.dt, ARM)
    end_error = np.linalg.norm(orientation_error(R_hold, ARM.forward_kinematics(q)[0]))
    assert end_error < 0.01 * start_error


def test_infeasible_gives_zero_velocity_and_says_why() -> None:
    config = replace(
        CFG, hold_orientation=True, velocity_scale=0.001, max_orientation_correction=5.0
    )
    qp = TeleopQp(ARM, config)
    R, _ = ARM.forward_kinematics(ARM.home)
    R_hold = Rotation.from_rotvec([0.0, 0.0, 0.8]).as_matrix() @ R  # needs ~4 rad/s
    r = qp.solve(QpState(ARM.home, R_hold), np.zeros(6))
    assert r.status == STATUS_INFEASIBLE
    assert "infeasible" in r.detail
    assert np.array_equal(r.qdot, np.zeros(7))


def test_solver_hitting_its_iteration_cap_gives_zero() -> None:
    qp = TeleopQp(ARM, replace(CFG, max_iter=1))
    r = qp.solve(QpState(ARM.home), np.array([0, 0, 0, 0.05, 0, 0]))
    assert r.status == STATUS_SOLVER_ERROR
    assert np.array_equal(r.qdot, np.zeros(7))


@pytest.mark.parametrize("solver", ["clarabel", "cvxpy"])
def test_solver_exception_gives_zero(solver: str, monkeypatch: pytest.MonkeyPatch) -> None:
    qp = TeleopQp(ARM, CFG, solver=solver)

    def boom(*_a: object, **_k: object) -> None:
        raise (
            cp.SolverError("forced failure") if solver == "cvxpy" else ValueError("forced failure")
        )

    if solver == "cvxpy":
        monkeypatch.setattr(qp.backend.problem.problem, "solve", boom)
    else:
        monkeypatch.setattr(qp_module.clarabel, "DefaultSolver", boom)
    r = qp.solve(QpState(ARM.home), np.array([0, 0, 0, 0.05, 0, 0]))
    assert r.status == STATUS_SOLVER_ERROR and "forced failure" in r.detail
    assert np.array_equal(r.qdot, np.zeros(7))


TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}


def agreement_cases(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Seeded (q, v_d): well-conditioned poses, every third with one joint at its limit
    margin (its damper bound active), and twists up to the teleop's clip limits."""
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < n:
        q = ARM.home + rng.uniform(-0.6, 0.6, ARM.dof)
        if len(cases) % 3 == 0:
            k = rng.integers(ARM.dof)
            q[k] = rng.choice([ARM.lower[k] + 0.03, ARM.upper[k] - 0.03])
        q = np.clip(q, ARM.lower, ARM.upper)
        if ARM.manipulability(q) > 0.03:
            cases.append((q, clip_twist(rng.normal(size=6) * 0.5, CFG)))
    return cases


@pytest.mark.parametrize("hold", [False, True])
def test_direct_clarabel_matches_the_cvxpy_reference(hold: bool) -> None:
    """The 100 Hz solver (Clarabel's own API) and the readable cvxpy formulation solve the
    same QP: same status and, both solved tightly, the same qdot and alpha, limits active in
    many cases. (At the default tolerances both stop ~1e-3 rad/s apart along the arm's
    weakly damped null space: the cost there is only qdot_damping ||qdot||^2.)"""
    config = replace(CFG, hold_orientation=hold, max_iter=200)
    direct, reference = TeleopQp(ARM, config), TeleopQp(ARM, config, solver="cvxpy")
    for name, value in TIGHT.items():
        setattr(direct.backend.settings, name, value)
    reference.backend.options.update(TIGHT)
    active = 0
    for q, v in agreement_cases(60, seed=7):
        R = ARM.forward_kinematics(q)[0]
        a, b = direct.solve(QpState(q, R), v), reference.solve(QpState(q, R), v)
        assert a.status == b.status == STATUS_OK
        assert np.allclose(a.qdot, b.qdot, atol=5e-5), (q, v)
        assert abs(a.alpha_r - b.alpha_r) < 5e-5 and abs(a.alpha_p - b.alpha_p) < 5e-5
        lo, hi = joint_rate_bounds(q, ARM, config)
        active += bool(
            np.any(np.isclose(a.qdot, lo, atol=1e-7) | np.isclose(a.qdot, hi, atol=1e-7))
        )
    assert active >= 10  # the comparison covers active limits, not only free solutions


def test_controller_publishes_zero_on_solver_failure() -> None:
    controller = TeleopController(ARM, replace(CFG, max_iter=1))
    q_before = controller.q_d.copy()
    tick = controller.step(TwistSample(np.array([0, 0, 0, 0.05, 0, 0]), True, 0.0), 0.0)
    assert tick.status == STATUS_SOLVER_ERROR
    assert np.array_equal(tick.qdot, np.zeros(7)) and np.array_equal(tick.q_d, q_before)


@pytest.mark.parametrize(
    ("q", "v"),
    [
        (np.full(7, np.nan), np.zeros(6)),
        (ARM.home, np.array([np.nan, 0, 0, 0, 0, 0])),
        (ARM.home, np.zeros(5)),
        (np.zeros(3), np.zeros(6)),
    ],
)
def test_bad_input_gives_zero(qp: TeleopQp, q: np.ndarray, v: np.ndarray) -> None:
    r = qp.solve(QpState(q), v)
    assert r.status == STATUS_BAD_INPUT
    assert np.array_equal(r.qdot, np.zeros(7))


def test_never_nan_on_hostile_commands(qp: TeleopQp) -> None:
    """Random poses (incl. limits and the straight-arm singularity) and huge twists."""
    rng = np.random.default_rng(3)
    poses = [rng.uniform(ARM.lower, ARM.upper) for _ in range(40)]
    poses += [np.zeros(7), ARM.lower.copy(), ARM.upper.copy()]
    for q in poses:
        v = rng.normal(size=6) * rng.choice([1e-6, 0.1, 10.0, 1e4])
        r = qp.solve(QpState(q), v)
        assert np.all(np.isfinite(r.qdot)) and np.isfinite(r.alpha_r) and np.isfinite(r.alpha_p)
        lo, hi = joint_rate_bounds(q, ARM, CFG)
        assert np.all(r.qdot >= lo - 1e-9) and np.all(r.qdot <= hi + 1e-9)
        assert r.status in (STATUS_OK, STATUS_SOLVER_ERROR, STATUS_INFEASIBLE)


def test_integrate_clamps_inside_limits() -> None:
    q = integrate(ARM.upper - 0.001, np.full(7, 10.0), 0.01, ARM)
    assert np.array_equal(q, ARM.upper)
    q = integrate(ARM.lower + 0.001, np.full(7, -10.0), 0.01, ARM)
    assert np.array_equal(q, ARM.lower)
    assert np.allclose(integrate(ARM.home, np.ones(7), 0.01, ARM), ARM.home + 0.01)


@pytest.mark.parametrize(
    ("field", "value"),
    [("rate_hz", 0.0), ("eps_r", -1.0), ("damper_gain", 500.0), ("velocity_scale", 1.5),
     ("max_iter", 0), ("input_timeout_s", -0.1)],
)  # fmt: skip
def test_config_rejects_bad_values(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        TeleopConfig(**{field: value})


def test_benchmark_helpers_report_what_they_measured() -> None:
    from services.teleop.bench import benchmark_qp, measure_deadline_misses

    r = benchmark_qp(40, CFG)
    assert r["n_ticks"] == 40 and 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
    assert r["ok_share"] == 1.0
    d = measure_deadline_misses(0.3, CFG)
    assert d["ticks"] > 0 and 0.0 <= d["miss_share"] <= 1.0
    assert d["ticks"] + d["skipped"] <= 31
