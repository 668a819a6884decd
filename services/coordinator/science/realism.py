"""`flextrack realism`: how much a robot endpoint behaves like the real Baxter.

Every figure is measured through the robot contract alone (reset + lockstep trajectories,
open loop, k = 0), so it runs the same against an emulator and a real arm behind the bridge:

    report = measure_realism(robot, arm)     # RealismReport; .to_dict() is the --json object

- quantization_rad: smallest nonzero step of measured q over every run below.
- noise_mrad (per joint): std of the residual after a 9-sample cubic Savitzky-Golay fit
  (the method used on the public Baxter recordings) over the last 2 s of the static hold
  below: the sensor alone. motion_residual_mrad: the same on the repeat runs, i.e. sensor
  noise plus what stale and duplicated samples add in motion.
- repeatability_mrad (per joint): std across `repeats` (>= 5) runs of the same 25 s command
  (the unseen test sinusoid), each after a reset to its start, averaged over time.
- delay_ms: onset of the impulse response, estimated by cross-correlating white-velocity
  commands (3 runs pooled) with the response: first lag above 10 % of the peak,
  interpolated, of the joints' normalised responses summed (per joint in
  delay_ms_per_joint). It is transport delay plus the first ms of the servo's own rise.
- static_error_rad (per joint): a 3 s smooth move from home to a pose, a 12 s hold; mean
  |q - q_c| over the hold's last 2 s.
- hysteresis_mrad (per joint): quasi-static loop width on a slow triangle (staircase of
  +-0.05 rad in 0.01 rad steps, each held 2 s): mean over the inner levels of
  |q reached going down - q reached going up|.

REFERENCE holds the real-Baxter figures these are printed next to (issue 10, public
recordings and Rethink's documentation).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from services.coordinator.science import trajectories
from shared.robot import Robot
from shared.robot_description import ArmDescription

RATE_HZ = 100.0
REFERENCE = {
    "quantization_rad": "3.835e-4 (14-bit, 2 pi / 16384)",
    "noise_mrad": "0.35-0.55 per joint",
    "repeatability_mrad": "0.6-8 per joint (file means 2.6-4.1)",
    "delay_ms": ">= 4.6 internal + 0-10 bridge loop",
    "static_error_rad": "< 0.0087 (0.5 deg)",
    "hysteresis_mrad": "not published",
}


@dataclass
class RealismReport:
    quantization_rad: float
    noise_mrad: list[float]
    motion_residual_mrad: list[float]
    repeatability_mrad: list[float]
    delay_ms: float
    delay_ms_per_joint: list[float]
    static_error_rad: list[float]
    hysteresis_mrad: list[float]
    repeats: int
    plant: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def savgol_residual(q: np.ndarray, window: int = 9, order: int = 3) -> np.ndarray:
    """q minus its centred least-squares polynomial fit (Savitzky-Golay), valid rows only."""
    h = window // 2
    x = np.arange(-h, h + 1, dtype=float)
    V = np.vander(x, order + 1, increasing=True)
    centre = np.linalg.pinv(V)[0]  # weights giving the fitted value at x = 0
    smooth = np.stack(
        [np.convolve(q[:, j], centre[::-1], mode="valid") for j in range(q.shape[1])], axis=1
    )
    return q[h : len(q) - h] - smooth


def quantization_step(runs: list[np.ndarray]) -> float:
    """Smallest nonzero |step| of measured q, rad (0 if nothing ever moved)."""
    steps = np.concatenate([np.abs(np.diff(r, axis=0)).ravel() for r in runs])
    steps = steps[steps > 1e-12]
    return float(steps.min()) if len(steps) else 0.0


def cross_correlation(command: np.ndarray, response: np.ndarray, max_lag: int = 30) -> np.ndarray:
    """(max_lag, J): per joint, the cross-correlation of the command's and the response's
    increments at lags 0..max_lag-1 (a white-increment command makes it the impulse
    response)."""
    du = np.diff(command, axis=0)
    dy = np.diff(response, axis=0)
    du = du - du.mean(axis=0)
    dy = dy - dy.mean(axis=0)
    n = len(du)
    return np.stack([np.einsum("ij,ij->j", du[: n - k], dy[k:]) for k in range(max_lag)])


def onset_ms(c: np.ndarray, fraction: float = 0.1) -> float:
    """First lag (ms, interpolated) where an impulse response c (lags) exceeds `fraction` of
    its peak; nan if it never rises."""
    peak = c.max()
    if not peak > 0:
        return float("nan")
    above = int(np.flatnonzero(c >= fraction * peak)[0])
    if above == 0:
        return 0.0
    frac = (fraction * peak - c[above - 1]) / (c[above] - c[above - 1])
    return float(1e3 * (above - 1 + frac) / RATE_HZ)


def white_velocity_command(arm: ArmDescription, n: int, seed: int = 11) -> np.ndarray:
    """Around home: increments white (std 4 mrad per tick) and bounded (AR(1) position)."""
    rng = np.random.default_rng(seed)
    q = np.zeros((n, arm.dof))
    for i in range(1, n):
        q[i] = 0.985 * q[i - 1] + 4e-3 * rng.standard_normal(arm.dof)
    ramp = np.clip(np.arange(n) / 100.0, 0, 1)[:, None]  # 1 s fade-in from rest
    return arm.home + ramp * q


def staircase(arm: ArmDescription, amplitude=0.05, step=0.01, hold_s=2.0) -> tuple:
    """Up from -A to +A and back down in steps, every joint at once around home."""
    levels_up = np.arange(-amplitude, amplitude + 1e-9, step)
    levels = np.concatenate([[0.0], levels_up, levels_up[::-1][1:]])
    hold = int(hold_s * RATE_HZ)
    cmd = np.repeat(levels, hold)[:, None] * np.ones(arm.dof) + arm.home
    return cmd, levels, hold, len(levels_up)


def measure_realism(
    robot: Robot, arm: ArmDescription, repeats: int = 5, plant: str = "", log=lambda _: None
) -> RealismReport:
    if repeats < 2:
        raise ValueError(f"repeats must be >= 2, got {repeats}")
    params = trajectories.GeneratorParams(n_samples=2500)
    q_c = trajectories.test_sinusoid(arm, params)
    runs = []
    for r in range(repeats):
        log(f"repeat {r + 1}/{repeats} of the 25 s test sinusoid")
        runs.append(np.asarray(robot.run_trajectory(q_c, start=q_c[0], reset=True).position))
    Q = np.stack(runs)  # repeats x N x J
    repeat_std = Q.std(axis=0, ddof=1).mean(axis=0)
    motion_residual = np.mean([savgol_residual(r).std(axis=0) for r in runs], axis=0)

    log("impulse response (white-velocity commands)")
    corr = np.zeros((30, arm.dof))
    for seed in (11, 12, 13):  # three runs pooled: one is too noisy at 14-bit resolution
        cmd = white_velocity_command(arm, 2500, seed)
        resp = np.asarray(robot.run_trajectory(cmd, start=cmd[0], reset=True).position)
        corr += cross_correlation(cmd[100:], resp[100:])
        runs.append(resp)
    per_joint = np.array([onset_ms(corr[:, j]) for j in range(arm.dof)])
    pooled = onset_ms((corr / np.maximum(corr.max(axis=0), 1e-12)).sum(axis=1))

    log("static error (hold a pose)")
    offset = np.array([0.2, -0.15, 0.2, 0.25, -0.2, 0.2, 0.3])
    pose = np.clip(arm.home + offset, arm.lower, arm.upper)
    move = smooth_move(arm.home, pose, 300)
    hold = np.repeat(pose[None], 1200, axis=0)
    path = np.concatenate([move, hold])
    resp = np.asarray(robot.run_trajectory(path, start=arm.home, reset=True).position)
    static = np.abs(resp[-200:] - pose).mean(axis=0)
    noise = savgol_residual(resp[-200:]).std(axis=0)
    runs.append(resp)

    log("hysteresis (slow staircase triangle)")
    cmd, levels, hold_n, n_up = staircase(arm)
    resp = np.asarray(robot.run_trajectory(cmd, start=cmd[0], reset=True).position)
    runs.append(resp)
    tail = hold_n // 4
    settled = np.stack(
        [resp[(i + 1) * hold_n - tail : (i + 1) * hold_n].mean(axis=0) for i in range(len(levels))]
    )
    up = settled[1 : 1 + n_up]  # levels -A .. +A
    down = settled[n_up:][::-1]  # the same levels, reached from above
    inner = slice(1, n_up - 1)
    width = np.abs(down[inner] - up[inner]).mean(axis=0)
    return RealismReport(
        quantization_rad=quantization_step(runs),
        noise_mrad=(1e3 * noise).tolist(),
        motion_residual_mrad=(1e3 * motion_residual).tolist(),
        repeatability_mrad=(1e3 * repeat_std).tolist(),
        delay_ms=pooled,
        delay_ms_per_joint=per_joint.tolist(),
        static_error_rad=static.tolist(),
        hysteresis_mrad=(1e3 * width).tolist(),
        repeats=repeats,
        plant=plant,
    )


def smooth_move(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """Minimum-jerk move from a to b in n samples."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    return a + (b - a) * (10 * s**3 - 15 * s**4 + 6 * s**5)
