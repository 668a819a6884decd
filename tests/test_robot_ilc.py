"""Robot-side ILC on a numpy plant: the measured error goes down, limits are respected."""

from __future__ import annotations

import numpy as np

from services.coordinator.science.robot_ilc import (
    RobotIlcConfig,
    error_norm,
    inverse_model_ilc,
    robot_ilc,
)


def lagging_plant(u: np.ndarray) -> np.ndarray:
    """Two coupled joints, first-order lag + one tick of delay: a strictly proper MIMO LTI."""
    y = np.zeros_like(u)
    state = u[0].copy()
    coupling = np.array([[0.2, 0.02], [0.03, 0.15]])
    for t in range(1, len(u)):
        state = state + coupling @ (u[t - 1] - state)
        y[t] = state
    y[0] = u[0]
    return y


def _desired(n: int = 300) -> np.ndarray:
    t = np.arange(n) / 100.0
    s = 0.5 * (1 - np.cos(2 * np.pi * t / t[-1]))
    return np.stack([0.4 * s, -0.3 * s], axis=1)


def test_model_free_ilc_reduces_measured_error() -> None:
    q_d = _desired()
    errors = []
    result = robot_ilc(
        lagging_plant,
        q_d,
        config=RobotIlcConfig(iterations=6),
        progress=lambda it, e: errors.append(e),
    )
    assert result.errors[0] == error_norm(lagging_plant(q_d), q_d)
    assert result.errors[-1] < 0.3 * result.errors[0]
    assert all(b <= a for a, b in zip(result.errors, result.errors[1:], strict=False))
    assert result.trials >= 1 + 6  # initial run + a gradient trial and line search per iteration
    assert errors == result.errors


def test_exact_adjoint_gradient_also_converges() -> None:
    """Supplying the gradient skips the probe trial (as the learned-model direction does)."""
    q_d = _desired()

    def finite_difference_adjoint(u: np.ndarray, e: np.ndarray) -> np.ndarray:
        # Linear plant: G* e = J^T e with J the (N J x N J) input-output map.
        n, j = u.shape
        base = lagging_plant(np.zeros_like(u))
        g = np.zeros_like(u)
        for k in range(n):
            for i in range(j):
                du = np.zeros_like(u)
                du[k, i] = 1.0
                g[k, i] = np.sum((lagging_plant(du) - base) * e)
        return g

    q_d = q_d[:80]
    result = robot_ilc(
        lagging_plant, q_d, gradient=finite_difference_adjoint, config=RobotIlcConfig(iterations=4)
    )
    assert result.errors[-1] < 0.5 * result.errors[0]
    # the first input 3 times (trial-to-trial spread), then line search only, no probes
    assert result.trials == 3 + 3 * (len(result.errors) - 1)
    assert result.repeat_l2 == 0.0 and result.repeat_error_spread == 0.0  # repeatable plant


def test_clamp_is_applied_to_every_candidate() -> None:
    q_d = _desired()
    sent = []

    def recording_plant(u: np.ndarray) -> np.ndarray:
        sent.append(u.copy())
        return lagging_plant(u)

    robot_ilc(
        recording_plant,
        q_d,
        config=RobotIlcConfig(iterations=3),
        clamp=lambda u: np.clip(u, -0.35, 0.35),
    )
    assert len(sent) > 4
    assert all(np.max(np.abs(u)) <= 0.35 + 1e-12 for u in sent)


def test_on_a_non_repeatable_plant_it_does_not_chase_noise() -> None:
    """A plant whose output is q_d plus fresh noise whatever the input: nothing to learn.
    With the repeat check no lucky trial is taken for progress; without it, some is."""
    q_d = _desired()

    def run(check: bool) -> tuple:
        rng = np.random.default_rng(0)
        plant = lambda u: q_d + 2e-3 * rng.standard_normal(q_d.shape)  # noqa: E731
        cfg = RobotIlcConfig(iterations=6, repeat_check=check)
        return robot_ilc(plant, q_d, config=cfg)

    honest, greedy = run(True), run(False)
    assert honest.repeat_l2 > 0
    assert np.array_equal(honest.input, q_d)  # never moved: no step beat the spread
    assert not np.array_equal(greedy.input, q_d)  # took a lucky trial for an improvement
    assert np.max(np.abs(greedy.input - q_d)) <= 6 * RobotIlcConfig.max_step + 1e-9  # bounded


def test_the_noise_guard_does_not_stall_above_the_noise() -> None:
    """Noise whose vector norm is a few times the error a few iterations leave: the guard on
    the error norm's spread lets ILC go on down toward the noise floor, where a guard of the
    whole noise norm (the rule before issue 23) stopped as soon as a step gained less."""
    q_d = _desired()
    rng = np.random.default_rng(3)

    def noisy(u: np.ndarray) -> np.ndarray:
        return lagging_plant(u) + 1e-3 * rng.standard_normal(u.shape)

    result = robot_ilc(noisy, q_d, config=RobotIlcConfig(iterations=10))
    assert result.repeat_error_spread < 0.2 * result.repeat_l2
    gains = -np.diff(result.errors)
    assert np.any((gains > 0) & (gains < result.repeat_l2))  # steps the old guard refused
    # down to the floor: a measured error is at least the noise's own norm (repeat_l2)
    assert result.errors[-1] < 1.2 * result.repeat_l2


def test_inverse_model_ilc_contracts_on_a_lagging_plant() -> None:
    """An approximate inverse (a 30 % wrong lag) as the learning operator: the error shrinks
    every trial and the best input beats the inverse's own feedforward by a wide margin."""
    a = 0.8  # plant: y_t = a y_{t-1} + (1 - a) u_t (first-order lag, rest at u_0)

    def plant(u):
        y, prev = np.empty_like(u), u[0].copy()
        for t in range(len(u)):
            prev = a * prev + (1 - a) * u[t]
            y[t] = prev
        return y

    def inverse(y, a_hat=0.7):  # u_t = (y_t - a_hat y_{t-1}) / (1 - a_hat)
        prev = np.vstack([y[:1], y[:-1]])
        return (y - a_hat * prev) / (1 - a_hat)

    t = np.linspace(0, 2 * np.pi, 300)[:, None]
    q_d = np.hstack([np.sin(t), 0.5 * np.cos(2 * t)])
    res = inverse_model_ilc(plant, q_d, inverse, iterations=5)
    assert res.trials == 5
    assert all(b < a_ for a_, b in zip(res.errors, res.errors[1:], strict=False)), res.errors
    assert res.errors[-1] < 0.2 * res.errors[0]
    assert np.allclose(plant(res.input), res.output)
