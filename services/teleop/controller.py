"""The teleop tick, free of any transport: gate the input, solve the QP, integrate q_d.

    controller = TeleopController(load_arm(), TeleopConfig())      # starts at arm.home
    tick = controller.step(TwistSample(twist, deadman=True, time_s=now), now_s=now)
    tick.q_d, tick.status                                          # publish these

`run_script` plays a scripted session offline, tick by tick, deterministically: the same
script, arm and config always give the same q_d trajectory (the experiments' teleop study
uses it; the live service runs the same `TeleopController`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from services.teleop.config import TeleopConfig
from services.teleop.qp import STATUS_OK, QpState, TeleopQp, integrate
from shared.messages import DesiredSetpoint, now
from shared.robot_description import ArmDescription
from shared.teleop_script import TwistScript

STATUS_DEADMAN = "deadman_released"
STATUS_INPUT_LOST = "input_lost"


@dataclass(frozen=True)
class TwistSample:
    """The newest input: a commanded twist and when it arrived (the reader's clock)."""

    twist: np.ndarray  # (6,) rad/s then m/s, base frame
    deadman: bool  # True while the user holds the deadman
    time_s: float  # arrival time, s, on the same clock as the `now_s` it is gated at


def clip_twist(twist: np.ndarray, config: TeleopConfig) -> np.ndarray:
    """Clip the angular and linear parts to their configured maximum norms."""
    out = np.array(twist, dtype=float)
    limits = ((slice(0, 3), config.max_angular_speed), (slice(3, 6), config.max_linear_speed))
    for part, limit in limits:
        norm = float(np.linalg.norm(out[part]))
        if norm > limit:
            out[part] *= limit / norm
    return out


def gate_twist(
    sample: TwistSample | None, now_s: float, config: TeleopConfig
) -> tuple[np.ndarray, str]:
    """(v_d, status): zero with the reason when the deadman is released or the input is lost
    (no sample, a stale one older than input_timeout_s, or a malformed one)."""
    if sample is None or now_s - sample.time_s > config.input_timeout_s:
        return np.zeros(6), STATUS_INPUT_LOST
    twist = np.asarray(sample.twist, dtype=float)
    if twist.shape != (6,) or not np.all(np.isfinite(twist)):
        return np.zeros(6), STATUS_INPUT_LOST
    if not sample.deadman:
        return np.zeros(6), STATUS_DEADMAN
    return clip_twist(twist, config), STATUS_OK


@dataclass(frozen=True)
class Tick:
    """What one 100 Hz tick produced."""

    q_d: np.ndarray  # (dof,) next desired setpoint, rad, inside the joint limits
    qdot: np.ndarray  # (dof,) joint velocity that led there, rad/s (zero unless status ok)
    v_d: np.ndarray  # (6,) twist the QP was asked for after gating and clipping
    status: str  # "ok", "deadman_released", "input_lost", "infeasible", "solver_error", ...
    alpha_r: float
    alpha_p: float
    solve_time_s: float  # 0 when the QP was skipped (no input)
    detail: str = ""
    achieved: np.ndarray | None = None  # (6,) J(q) qdot: the twist the arm gets, rad/s; m/s


class TeleopController:
    """q_d state of one teleop session; `step` once per tick."""

    def __init__(self, arm: ArmDescription, config: TeleopConfig, start: np.ndarray | None = None):
        self.arm = arm
        self.config = config
        self.qp = TeleopQp(arm, config)
        self.reset(start)

    def reset(self, start: np.ndarray | None = None) -> np.ndarray:
        """Restart at `start` (default arm.home) and hold that pose's tool orientation."""
        q = self.arm.home if start is None else self.arm.check_joint_vector(start)
        if not np.all(np.isfinite(q)) or np.any(q < self.arm.lower) or np.any(q > self.arm.upper):
            raise ValueError(
                f"start pose must be finite and inside the joint limits "
                f"[{self.arm.lower.round(3)}, {self.arm.upper.round(3)}] rad, got {q}"
            )
        self.q_d = np.array(q, dtype=float)
        self.hold_rotation, _ = self.arm.forward_kinematics(self.q_d)
        return self.q_d.copy()

    def step(self, sample: TwistSample | None, now_s: float) -> Tick:
        """Gate the input at time now_s (s), solve the QP, integrate one dt. Never NaN."""
        v_d, status = gate_twist(sample, now_s, self.config)
        zero = np.zeros(self.arm.dof)
        if status != STATUS_OK:
            # a released deadman or lost input means stop now: no QP, exactly zero velocity
            return Tick(self.q_d.copy(), zero, v_d, status, 0.0, 0.0, 0.0)
        result = self.qp.solve(QpState(self.q_d, self.hold_rotation), v_d)
        qdot = result.qdot if result.status == STATUS_OK else zero
        J = self.qp.jacobian  # J(q) of this solve: no second computation
        achieved = np.zeros(6) if J is None or result.status != STATUS_OK else J @ qdot
        self.q_d = integrate(self.q_d, qdot, self.config.dt, self.arm)
        return Tick(
            self.q_d.copy(), qdot.copy(), v_d, result.status, result.alpha_r, result.alpha_p,
            result.solve_time_s, result.detail, achieved,
        )  # fmt: skip

    def at_limit(self, slack: float = 0.02) -> list[str]:
        """Joints of q_d within the QP's limit margin plus `slack` (rad) of a joint limit."""
        near = self.config.limit_margin + slack
        q, arm = self.q_d, self.arm
        close = (q - arm.lower < near) | (arm.upper - q < near)
        return [name for name, c in zip(arm.joint_names, close, strict=True) if c]


def setpoint_message(
    index: int, tick: Tick, controller: TeleopController, source: str = ""
) -> DesiredSetpoint:
    """The DesiredSetpoint a tick publishes (the service's, and the bench's tick work)."""
    return DesiredSetpoint(
        seq=index, stamp=now(), position=tick.q_d, joint_velocity=tick.qdot,
        status=tick.status, source=source, commanded=tick.v_d, achieved=tick.achieved,
        at_limit=controller.at_limit(),
    )  # fmt: skip


@dataclass(frozen=True)
class ScriptRun:
    """A scripted session played offline. Row k is tick k, at t = k / rate_hz."""

    start: np.ndarray  # (dof,) pose before the first tick, rad
    t: np.ndarray  # (N,) s
    q_d: np.ndarray  # (N, dof) desired setpoint published at each tick, rad
    qdot: np.ndarray  # (N, dof) rad/s
    v_d: np.ndarray  # (N, 6) gated, clipped command
    alpha: np.ndarray  # (N, 2) alpha_r, alpha_p (0 on ticks that skipped the QP)
    status: list[str]  # (N,) tick status
    solve_time_s: np.ndarray  # (N,) s, 0 on ticks that skipped the QP


def run_script(
    script: TwistScript,
    arm: ArmDescription,
    config: TeleopConfig,
    start: np.ndarray | None = None,
) -> ScriptRun:
    """Play `script` through a fresh TeleopController at config.rate_hz from t = 0 to the
    last sample (inclusive). Deterministic except for `solve_time_s`: the solver's wall-time
    cap is lifted so machine load cannot change the answer."""
    controller = TeleopController(arm, replace(config, time_limit_s=None), start)
    start_q = controller.q_d.copy()
    n = math.floor(script.duration_s * config.rate_hz + 1e-9) + 1
    ts = np.arange(n) / config.rate_hz
    ticks = []
    for t in ts:
        s = script.sample_at(float(t))
        sample = None if s is None else TwistSample(s[0], s[1], float(t))
        ticks.append(controller.step(sample, float(t)))
    return ScriptRun(
        start=start_q,
        t=ts,
        q_d=np.array([k.q_d for k in ticks]),
        qdot=np.array([k.qdot for k in ticks]),
        v_d=np.array([k.v_d for k in ticks]),
        alpha=np.array([[k.alpha_r, k.alpha_p] for k in ticks]),
        status=[k.status for k in ticks],
        solve_time_s=np.array([k.solve_time_s for k in ticks]),
    )
