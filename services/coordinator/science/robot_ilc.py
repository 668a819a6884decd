"""Gradient ILC run on the robot itself (the paper's last remark of Section V-C).

Each trial plays an input u open loop (lockstep trajectory mode) and measures q. The update
is u <- u - alpha * g, where g approximates the gradient of ||q(u) - q_d||^2 / 2 w.r.t. u:

- `model-free` (default; RPI's RobotStudio_EGM_ILC): one extra trial with the time-reversed
  error added to the input; the time-reversed output difference approximates G* e, the
  adjoint of the (linearised) robot applied to the error. For a coupled MIMO arm this is
  G evaluated in reversed time, which equals G* exactly only when the impulse response is
  symmetric; it is close here because the joint coupling is weak compared with each joint's
  own response.
- `model`: the exact adjoint of the learned forward model at u (inference service's
  gradient queryable), applied to the error measured on the robot.

alpha comes from a bounded line search: a few trials at candidate step sizes, keep the best,
shrink the candidates when none improves. Starting from u = q_d and iterating until the
error stops improving gives the best feedforward the robot allows (the "limit" column).

A real arm does not repeat itself: the same u played twice gives two slightly different q.
Picking the best of several noisy trials would then "improve" by luck and chase noise. So
the first input is played `repeats` times (3): the l2 norm of the first two runs'
difference, / sqrt(2), is the spread of one trial's error vector (`repeat_l2`, 0 on a
repeatable plant), and the standard deviation of the error norms the spread of the error
norm itself (`repeat_error_spread`). The best so far starts at their mean; a candidate is
accepted only if it beats it by `guard_sigmas` (3) of the latter: what a lucky trial can
fake is a change of the scalar error, not the whole noise vector. (Until
issue 23 the guard was `repeat_l2`, which on the baxter plant is about the size of the
error left after 4-5 iterations: the limit then stalled there, 93.7 % on the sinusoid where
the same iterations without a guard reach 96 %.) The input never moves more than
`max_step` per iteration and stays clamped: ILC stays bounded on any plant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Plant = Callable[[np.ndarray], np.ndarray]  # u (N x J) -> measured q (N x J), one trial
Gradient = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (u, e) -> G* e (N x J)


@dataclass(frozen=True)
class RobotIlcConfig:
    iterations: int = 8  # each costs 1 gradient trial (model-free) + len(alphas) trials
    alphas: tuple[float, ...] = (0.5, 1.0, 1.5)  # line-search candidates, x the gradient
    epsilon: float = 1.0  # scale of the reversed-error probe: large enough to beat sensor noise
    tolerance: float = 1e-3  # stop when the relative improvement of an iteration is below this
    max_step: float = 0.2  # rad: no sample of u moves more than this in one iteration
    repeat_check: bool = True  # play the first input `repeats` times: the trial-to-trial spread
    repeats: int = 3  # plays of the first input (>= 2) when repeat_check
    guard_sigmas: float = 3.0  # a step must beat the best by this many error-norm spreads


@dataclass
class RobotIlcResult:
    input: np.ndarray  # best u found, N x J
    output: np.ndarray  # q measured with it
    errors: list[float] = field(default_factory=list)  # l2 error of the best u per iteration, rad
    trials: int = 0  # robot runs used
    repeat_l2: float = 0.0  # l2 spread of one trial of the same input (rad), see module doc
    repeat_error_spread: float = 0.0  # spread of one trial's error norm (rad): the guard


def error_norm(q: np.ndarray, q_d: np.ndarray) -> float:
    return float(np.sqrt(np.sum((q - q_d) ** 2)))


def model_free_gradient(
    plant: Plant,
    u: np.ndarray,
    y: np.ndarray,
    e: np.ndarray,
    epsilon: float,
    clamp: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """G* e from one extra trial: flip(G(u + eps flip(e)) - G(u)) / eps."""
    probe_input = u + epsilon * e[::-1]
    if clamp is not None:
        probe_input = clamp(probe_input)
    return (plant(probe_input) - y)[::-1] / epsilon


class _CountedPlant:
    """The plant, counting its trials (robot runs)."""

    def __init__(self, plant: Plant) -> None:
        self.plant, self.trials = plant, 0

    def __call__(self, u: np.ndarray) -> np.ndarray:
        self.trials += 1
        return self.plant(u)


def _line_search(
    plant: Plant,
    q_d: np.ndarray,
    u: np.ndarray,
    g: np.ndarray,
    alphas: np.ndarray,
    clamp: Callable[[np.ndarray], np.ndarray],
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """One trial of u - a g for each candidate a; (error, a, input, output) of the best."""
    candidates = []
    for a in alphas:
        u_try = clamp(u - a * g)
        y_try = plant(u_try)
        candidates.append((error_norm(y_try, q_d), a, u_try, y_try))
    return min(candidates, key=lambda c: c[0])


def robot_ilc(
    plant: Plant,
    desired: np.ndarray,
    initial: np.ndarray | None = None,
    gradient: Gradient | None = None,
    config: RobotIlcConfig | None = None,
    progress: Callable[[int, float], None] | None = None,
    clamp: Callable[[np.ndarray], np.ndarray] | None = None,
) -> RobotIlcResult:
    """Iterate on the robot; `gradient=None` uses the model-free reversed-error trial.
    `clamp` keeps candidate inputs inside the joint limits before they are sent."""
    cfg = config or RobotIlcConfig()
    clamp = clamp or (lambda v: v)
    plant = _CountedPlant(plant)
    q_d = np.asarray(desired, float)
    u = clamp(q_d.copy() if initial is None else np.asarray(initial, float).copy())
    y = plant(u)
    best = error_norm(y, q_d)
    repeat = spread = 0.0
    if cfg.repeat_check:
        again = [plant(u) for _ in range(max(2, cfg.repeats) - 1)]
        repeat = error_norm(again[0], y) / np.sqrt(2.0)
        norms = [best] + [error_norm(r, q_d) for r in again]
        best, spread = float(np.mean(norms)), float(np.std(norms, ddof=1))
    margin = cfg.guard_sigmas * spread
    result = RobotIlcResult(
        input=u, output=y, errors=[best], repeat_l2=repeat, repeat_error_spread=spread
    )
    if progress:
        progress(0, best)
    alphas = np.array(cfg.alphas, float)
    failures = 0  # consecutive iterations where no candidate step improved
    for it in range(1, cfg.iterations + 1):
        e = y - q_d
        if gradient is None:
            g = model_free_gradient(plant, u, y, e, cfg.epsilon, clamp)
        else:
            g = gradient(u, e)
        scale = np.max(np.abs(g))
        if not np.isfinite(scale) or scale == 0:
            break
        cap = cfg.max_step / scale  # alpha beyond this moves some sample by more than max_step
        err, a_best, u_best, y_best = _line_search(plant, q_d, u, g, np.minimum(alphas, cap), clamp)
        accepted = err < best - margin  # a real improvement, not a lucky trial
        if accepted:
            improvement = (best - err) / best
            u, y, best = u_best, y_best, err
            # Recentre the candidates on the step that worked.
            alphas = a_best * np.array(cfg.alphas, float) / np.median(cfg.alphas)
            failures = 0
        else:
            alphas = alphas * 0.3
            failures += 1
        result.errors.append(best)
        if progress:
            progress(it, best)
        if (accepted and improvement < cfg.tolerance) or failures >= 3:
            break
    result.input, result.output, result.trials = u, y, plant.trials
    return result


Inverse = Callable[[np.ndarray], np.ndarray]  # a path (N x J) -> the input that gives it


def inverse_model_ilc(
    plant: Plant,
    desired: np.ndarray,
    inverse: Inverse,
    iterations: int = 3,
    clamp: Callable[[np.ndarray], np.ndarray] | None = None,
) -> RobotIlcResult:
    """ILC whose learning operator is an approximate inverse F of the plant (issue 23's
    ILC-derived targets): u_0 = F(q_d), u_{k+1} = u_k + F(q_d) - F(y_k). One trial per
    iteration (the gradient ILC above needs 1 + len(alphas)); for a linear F this is
    u_{k+1} = u_k + L (q_d - y_k), which contracts the error while F's error is smaller than
    the plant's gain. No noise guard: the best trial is kept, and `errors` lists every
    trial's l2 error, so a caller sees what it converged to."""
    clamp = clamp or (lambda v: v)
    q_d = np.asarray(desired, float)
    target = inverse(q_d)
    u = clamp(target.copy())
    result = RobotIlcResult(input=u, output=np.zeros_like(q_d), errors=[])
    best = np.inf
    for _ in range(max(1, iterations)):
        y = plant(u)
        err = error_norm(y, q_d)
        result.errors.append(err)
        result.trials += 1
        if err < best:
            best, result.input, result.output = err, u, y
        u = clamp(u + target - inverse(y))
    return result
