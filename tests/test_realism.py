"""flextrack realism's measurements on synthetic signals and a numpy robot with known
quantisation, noise, delay and play (no services)."""

from __future__ import annotations

import numpy as np
import pytest
from fakes.lockstep import trajectory_response

from services.coordinator.science.realism import (
    measure_realism,
    onset_ms,
    quantization_step,
    savgol_residual,
)
from shared.robot_description import load_arm

STEP = 2 * np.pi / 16384


def test_savgol_residual_of_white_noise_is_086_sigma() -> None:
    rng = np.random.default_rng(0)
    x = 1e-3 * rng.standard_normal((20000, 2)) + np.linspace(0, 1, 20000)[:, None] ** 2
    assert savgol_residual(x).std(axis=0) == pytest.approx(0.863e-3, rel=0.03)


def test_quantization_step_finds_the_encoder_quantum() -> None:
    q = np.round(np.cumsum(np.full((100, 7), 1e-4), axis=0) / STEP) * STEP
    assert quantization_step([q]) == pytest.approx(STEP)


def test_onset_of_a_pure_delay() -> None:
    c = np.zeros(30)
    c[3:] = np.exp(-np.arange(27) / 5.0)  # an impulse response starting at lag 3
    assert 20.0 < onset_ms(c) <= 30.0


class DelayRobot:
    """q(t) = quantised, noisy command of `delay` ticks ago, with a `play` deadband."""

    def __init__(self, delay: int = 3, play: float = 0.004, noise: float = 5e-4) -> None:
        self.delay, self.play, self.noise = delay, play, noise
        self.rng = np.random.default_rng(1)

    def run_trajectory(self, command, start=None, reset=True):
        u = np.concatenate([np.repeat(command[:1], self.delay, 0), command])[: len(command)]
        y = np.empty_like(u)
        x = u[0].copy()
        for i, target in enumerate(u):  # play operator: follows only beyond +-play/2
            x = np.clip(x, target - self.play / 2, target + self.play / 2)
            y[i] = x
        y = y + self.noise * self.rng.standard_normal(y.shape)
        return trajectory_response(np.round(y / STEP) * STEP, command)


def test_measure_realism_recovers_a_known_robot() -> None:
    r = measure_realism(DelayRobot(), load_arm(), repeats=5)
    assert r.quantization_rad == pytest.approx(STEP)
    assert all(0.4 < v < 0.6 for v in r.noise_mrad)  # 0.5 mrad x 0.86 + quantisation
    assert all(0.4 < v < 0.65 for v in r.repeatability_mrad)  # noise only: sqrt(0.5^2 + q^2/12)
    assert 20.0 < r.delay_ms <= 30.0
    assert all(3.0 < v < 5.0 for v in r.hysteresis_mrad)  # the 4 mrad play
    assert all(v < 0.003 for v in r.static_error_rad)  # play/2 at most
