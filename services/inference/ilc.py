"""Gradient-based MIMO ILC on the learned forward model (paper Sec. III-B, eq. ILC).

    u^{k+1} = u^k - alpha_k * d_k,   d_k = G*(e_k),   e_k = y(u^k) - q_d

`y(u)` is the forward GRU run over the whole trajectory at once: the N causal windows of u
(N, T, J) go through the model in one batched pass, row t of y predicting response row t (the
row convention of `models.forward_windows`: row t of the window ends with u row t, the response
row t is the state one tick after command row t was sent, compared with q_d row t).
Minimised: L(u) = 1/2 sum_t w_t |y_t(u) - q_d(t)|^2 (rad^2).

Direction (`IlcConfig.adjoint`):
- "gauss-newton" (default): d solves the linearised least-squares problem
  min |e - J d|_w^2 + mu^2 |d|^2 with J = dy/du at u^0, computed once and reused
  (`gauss_newton.py`: exact window Jacobians at knots, interpolated between, conjugate
  gradients). Steepest descent needs tens of iterations for what the model passes weakly (the
  first T rows, whose windows hold mostly the fixed rest before t = 0); a Gauss-Newton step
  divides by the gain instead, so 2-3 steps reach what 50 exact-adjoint iterations reach. Each
  iteration costs one forward pass and a solve without the model; the Jacobian about one
  forward pass. A step that does not descend is retried once with the Jacobian at the
  current u. It stops when the linearised model predicts less than `tolerance` progress.
- "exact": d = dL/du, the vector-Jacobian product of the error through the model
  by autograd, i.e. the exact adjoint of the learned (nonlinear, time-varying) model linearised
  at the current u. It is the true gradient, so a small enough step along it always descends,
  with no LTI approximation of a GRU whose gain depends on the pose.
- "lti": the paper's variant. G is approximated by the model's impulse response h(0..T)
  (J x J each), identified once by finite differences at rest; G* e is the time-reversed
  convolution sum_k h(k)^T e(t+k). No backprop: alpha minimises the linearised error
  |e - alpha G d|^2 in closed form and one forward pass checks it, so an iteration costs one
  forward pass (~1/3 of an exact iteration). The direction is only as good as the LTI fit.

Line search (1-D, on the model): Gauss-Newton variant, alpha = 1 (the step the linear model
predicts), halved until L decreases, forward passes only. Exact variant, one forward+backward
pass per trial step: alpha = the minimiser of the previous iteration's parabola (1 at first:
a residual model is near identity), accepted on sufficient decrease (Armijo), else the
minimiser of the parabola through L(0), L'(0) = -<g, d> and the trial (backtracking). The
pass that tests a step also yields the next gradient, so an iteration costs one
forward+backward pass. LTI variant: see above, with a parabola through three forward-only
evaluations as the fallback. Only steps that decrease L are taken, so the error history is
monotone by construction.

Start of the trajectory: for t < T-1 the window of row t reaches before t = 0. The model is told
the robot rested at a fixed command `rest` (default q_d(0)) before the trajectory: the
coordinator resets the robot there (TrajectoryRequest start = q_d(0)) before playing u. The
padding is a constant, not part of u: had it been u(0) itself (forward_windows' default), u(0)
would appear in T padded rows, get a T times larger gradient and make steepest descent zig-zag.
The first T rows get weight `IlcConfig.start_weight` (default 1: with a settled start they are as
valid as the rest, and the training windows are padded the same way; 0 ignores them).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from services.inference.gauss_newton import WindowJacobian, solve
from services.inference.kind_registry import role_of
from services.inference.lti import identify_impulse_response, lti_adjoint, lti_response
from services.inference.memory import with_memory_torch
from services.inference.models import forward_windows

ADJOINTS = ("gauss-newton", "exact", "lti")
TIME_BUDGET = "time budget"  # IlcResult.reason starts with this when the budget stopped it
ProgressFn = Callable[[int, float], None]  # (iteration, l2 error in rad)
Memory = Callable[[Tensor], Tensor] | None  # a trajectory (N, J) -> with its slow past (N, D)


@dataclass(frozen=True)
class IlcConfig:
    """Knobs of the offline ILC loop."""

    max_iterations: int = 50  # cap: the loop also stops when it no longer improves
    tolerance: float = 1e-2  # stop when (e_k - e_{k+1}) / e_k < tolerance (l2 error, rad;
    # gauss-newton: the decrease its linearised model predicts for the next step). Measured
    # (bench ilc, 2500 steps, paper-scale baxter model, 2026-12-15): gauss-newton 10.85 ->
    # 0.161 -> 0.0451 -> 0.0444 (next predicted 8e-5: stop) in 4 forward passes and one
    # Jacobian, 0.8 s CPU; 50 exact-adjoint iterations reach 0.217 (74 gradient passes, 28 s
    # CPU); the exact adjoint with this rule stops at 1.12 (11 gradient passes), the LTI
    # adjoint at 0.193 (51 forward passes, 8 s CPU)
    adjoint: str = "gauss-newton"  # "gauss-newton" (default), "exact" (steepest descent on the
    # autograd VJP) or "lti" (the paper's variant)
    floor: float = 1e-3  # rad RMS: stop below this model-predicted error. It is 10x below a
    # learned forward model's own accuracy (test MSE 2.3-3.7e-4 rad^2, RMS 1.5-1.9e-2 rad),
    # so further passes only polish the model, not the robot's tracking; it also ends
    # steepest descent's slow tail on the model's ill-conditioned directions. Measured
    # (issue 23, 2026-12-20, in process, 200-run set, 2500 steps): with the slow-past
    # channels 1e-4 took 18 / 19 / 10 iterations and 7.0 / 7.1 / 2.9 s on the sinusoid /
    # random / Cartesian paths, 1e-3 takes 3 / 4 / 2 and 1.3 / 1.2 / 0.6 s, tracking on the
    # plant 87.8 / 82.9 / 64.6 vs 87.8 / 82.8 / 65.0 %; without them 1e-3 also stops the
    # polishing that cost the Cartesian path 8 points (31.7 -> 39.6 %; the others equal). It
    # was 1e-4, set when the models' error was believed to be ~1e-3 rad RMS.
    start_weight: float = 1.0  # weight of the first T rows, whose windows reach before t = 0
    initial_step: float = 1.0  # first trial alpha: a residual forward model is near identity
    max_backtracks: int = 6  # halvings of alpha before declaring "no descent"
    chunk: int = 512  # windows per batched pass: bounds autograd memory, and measured faster
    # than one 2500-window pass (cache)
    jacobian_stride: int = 25  # gauss-newton: exact window Jacobians every this many rows
    # (interpolated between). Measured (bench ilc): 10, 25 and 50 give the same error to 3
    # digits after two steps
    damping: float = 0.1  # gauss-newton: mu, the model gain below which a direction is left
    # alone (J is dimensionless: rad out per rad in), so no error component is amplified more
    # than 1/(2 mu) = 5x. Measured (bench ilc, paper-scale baxter model, 2026-12-15): 1e-3,
    # 1e-2, 3e-2 and 0.1 reach the same 0.0444 rad in 3 iterations (max |u - q_d| 0.285 rad
    # each). On a weakly trained model (the e2e test's: 12 trajectories, 300 iterations) 1e-3
    # stalled at model error 4.15 rad with u up to 2.49 rad from q_d, 1e-2 reached 0.41 (1.47
    # rad), 0.1 reached 0.067 (0.20 rad); with 1e-3 RNN + ILC tracked worse than q_f = q_d
    cg_iterations: int = 10  # gauss-newton: conjugate-gradient iterations per step (the
    # residual is ~3e-4 of the right-hand side after 10 with the LTI preconditioner)
    time_budget_s: float | None = None  # wall time: an iteration that would end past it (as
    # long as the slowest pass so far) is not started; the best u so far is returned

    def __post_init__(self) -> None:
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint must be one of {ADJOINTS}, got {self.adjoint!r}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be > 0, got {self.time_budget_s}")
        if self.max_iterations < 0 or self.tolerance < 0 or self.chunk < 1:
            raise ValueError(
                "need max_iterations >= 0, tolerance >= 0, chunk >= 1, got "
                f"{self.max_iterations}, {self.tolerance}, {self.chunk}"
            )
        if self.jacobian_stride < 1 or self.cg_iterations < 1 or not self.damping >= 0:
            raise ValueError(
                "need jacobian_stride >= 1, cg_iterations >= 1, damping >= 0, got "
                f"{self.jacobian_stride}, {self.cg_iterations}, {self.damping}"
            )
        if not 0.0 <= self.start_weight <= 1.0:
            raise ValueError(f"start_weight must be in [0, 1], got {self.start_weight}")


@dataclass
class IlcResult:
    """Outcome of `run_ilc`. Error values are weighted l2 norms over all samples and joints."""

    u: np.ndarray  # (N, J) rad, the refined input (feedforward q_f)
    error_history: list[float]  # rad, [0] at u^0, then one per accepted iteration
    step_history: list[float] = field(default_factory=list)  # alpha_k of each iteration
    iterations: int = 0  # accepted iterations
    seconds: float = 0.0  # wall time of the whole loop
    converged: bool = False  # relative decrease fell below tolerance (or no descent left)
    reason: str = ""  # why the loop stopped
    forward_passes: int = 0  # whole-trajectory model passes without autograd (line search)
    gradient_passes: int = 0  # whole-trajectory forward+backward passes (exact adjoint)
    jacobians: int = 0  # Gauss-Newton Jacobian evaluations (~ one forward pass each)
    next_step: float = 1.0  # the trial alpha the next iteration would start from: a run
    # continued from `u` with IlcConfig(initial_step=next_step) goes on as if uninterrupted


def _check_model(model: torch.nn.Module) -> tuple[int, int]:
    cfg = getattr(model, "config", None)
    if role_of(model) != "forward":
        raise ValueError(f"ILC needs a forward model (kind 'forward'), got {cfg}")
    return int(cfg.window), int(cfg.joints)


def _as_traj(x: np.ndarray | Tensor, J: int, T: int, name: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != J:
        raise ValueError(f"{name} must be (N, J={J}) rad, got shape {a.shape}")
    if a.shape[0] < T:
        raise ValueError(f"{name} has N={a.shape[0]} samples; the model needs N >= T={T}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def error_weights(N: int, T: int, start_weight: float = 1.0) -> np.ndarray:
    """(N,) weight per output row: `start_weight` for the first T rows, else 1."""
    w = np.ones(N)
    w[: min(T, N)] = start_weight
    return w


def _dtype(model: torch.nn.Module) -> torch.dtype:
    return next(model.parameters()).dtype


def rest_windows(u: Tensor, rest: Tensor, T: int, memory: Memory = None) -> Tensor:
    """(N, T, D) causal windows of u (N, J) whose samples before t = 0 are the constant `rest`
    (J,): `models.forward_windows` of [rest, u] without its first row, so row t predicts
    response row t. With `memory` (the model's `memory_of`), each sample carries its
    slow-past channels (D = J + K J), the averages starting at rest. Differentiable w.r.t. u
    only."""
    x = torch.cat([rest[None].to(u.dtype), u])
    return forward_windows(x if memory is None else memory(x), T)[1:]


def memory_of(model: torch.nn.Module) -> Memory:
    """The forward model's slow-past augmentation (N, J) -> (N, D), or None without one."""
    cfg = model.config
    if not cfg.memory_s:
        return None
    return lambda x: with_memory_torch(x, cfg.memory_s, cfg.rate_hz)


def predict(
    model: torch.nn.Module, u: np.ndarray, rest: np.ndarray | None = None, chunk: int = 4096
) -> np.ndarray:
    """y(u): the forward model over a whole command trajectory (N, J) rad -> (N, J) rad, the
    robot resting at command `rest` (J,) rad (default u(0)) before t = 0."""
    T, J = _check_model(model)
    u_t = torch.as_tensor(_as_traj(u, J, T, "u"), dtype=_dtype(model))
    r = u_t[0] if rest is None else torch.as_tensor(rest, dtype=u_t.dtype)
    with torch.inference_mode():
        w = rest_windows(u_t, r, T, memory_of(model))
        y = torch.cat([model(w[i : i + chunk]) for i in range(0, len(w), chunk)])
    return y.double().numpy()


class _Objective:
    """L(u) = 1/2 sum w_t |y_t(u) - q_d(t)|^2 and its exact gradient, batched and chunked."""

    def __init__(
        self,
        model: torch.nn.Module,
        q_d: np.ndarray,
        weights: np.ndarray,
        rest: np.ndarray,
        chunk: int,
    ):
        self.model, self.chunk = model, chunk
        self.T = int(model.config.window)
        dt = _dtype(model)
        self.q_d = torch.as_tensor(q_d, dtype=dt)
        self.w = torch.as_tensor(weights, dtype=dt)[:, None]
        self.rest = torch.as_tensor(rest, dtype=dt)
        self.memory = memory_of(model)
        self.forward_passes = 0  # whole-trajectory passes without autograd
        self.gradient_passes = 0  # whole-trajectory forward+backward passes
        self.jacobians = 0

    def windows(self, u: Tensor) -> Tensor:
        return rest_windows(u, self.rest, self.T, self.memory)

    def _run(self, windows: Tensor) -> Tensor:
        c = self.chunk
        return torch.cat([self.model(windows[i : i + c]) for i in range(0, len(windows), c)])

    def error(self, u: Tensor) -> tuple[float, Tensor]:
        """(L, e) without autograd; e = y(u) - q_d (N, J)."""
        self.forward_passes += 1
        with torch.no_grad():
            e = self._run(self.windows(u)) - self.q_d
            return 0.5 * float((self.w * e * e).sum()), e

    def jacobian(self, u: Tensor, stride: int) -> WindowJacobian:
        """dy/du at u (`gauss_newton.WindowJacobian`)."""
        self.jacobians += 1
        with torch.no_grad():
            windows = self.windows(u)
        return WindowJacobian.at(self.model, windows, stride, self.chunk)

    def gradient(self, u: Tensor, error: Tensor | None = None) -> tuple[float, Tensor, Tensor]:
        """(L, dL/du, e). With `error` given, back-propagates that (N, J) error instead of
        y(u) - q_d (the robot-measured case) and L is 1/2 |error|_w^2."""
        self.gradient_passes += 1
        with torch.no_grad():
            windows = self.windows(u)
        grad_w = torch.zeros_like(windows)
        errs = []
        total = 0.0
        # Weights need no gradient: without this the GRU backward also computes theirs.
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        for p in trainable:
            p.requires_grad_(False)
        try:
            total = self._backprop(windows, grad_w, errs, error)
        finally:
            for p in trainable:
                p.requires_grad_(True)
        # Window gradient -> input gradient: the adjoint of the windowing (overlap-add).
        u_leaf = u.detach().requires_grad_(True)
        windows = self.windows(u_leaf)
        (g,) = torch.autograd.grad(windows, u_leaf, grad_outputs=grad_w)
        return total, g, torch.cat(errs)

    def _backprop(
        self, windows: Tensor, grad_w: Tensor, errs: list[Tensor], error: Tensor | None
    ) -> float:
        total = 0.0
        for i in range(0, len(windows), self.chunk):
            # Per chunk forward+backward into the window gradient: memory is one chunk's graph.
            wi = windows[i : i + self.chunk].detach().requires_grad_(True)
            y = self.model(wi)
            e = (y - self.q_d[i : i + self.chunk]) if error is None else error[i : i + self.chunk]
            e = e.detach()
            we = self.w[i : i + self.chunk] * e
            (gw,) = torch.autograd.grad(y, wi, grad_outputs=we)
            grad_w[i : i + self.chunk] = gw
            errs.append(e)
            total += 0.5 * float((we * e).sum())
        return total


def model_gradient(
    model: torch.nn.Module,
    u: np.ndarray,
    error: np.ndarray,
    weights: np.ndarray | None = None,
    rest: np.ndarray | None = None,
    chunk: int = 512,
) -> np.ndarray:
    """Model-based ILC direction for an error measured elsewhere (e.g. on the robot).

    Returns J(u)^T (w * error) (N, J) rad: the exact adjoint of the forward model linearised at
    the command `u` (N, J) rad, applied to `error` = q_measured - q_d (N, J) rad, the robot
    resting at command `rest` (default u(0), held fixed) before t = 0. With a model gain near 1
    the caller's step alpha is then near 1 as well."""
    T, J = _check_model(model)
    u = _as_traj(u, J, T, "command")
    error = _as_traj(error, J, T, "error")
    if error.shape != u.shape:
        raise ValueError(f"error {error.shape} and command {u.shape} must have the same shape")
    w = np.ones(len(u)) if weights is None else np.asarray(weights, dtype=np.float64)
    r = u[0] if rest is None else np.asarray(rest, dtype=np.float64)
    obj = _Objective(model, np.zeros_like(u), w, r, chunk)
    dt = _dtype(model)
    _, g, _ = obj.gradient(torch.as_tensor(u, dtype=dt), torch.as_tensor(error, dtype=dt))
    return g.double().numpy()


# ---------------------------------------------------------------- the loop


@dataclass
class _Iterate:
    """Where one ILC run is: the input u, its loss L = |w e|^2 / 2, error e, gradient g (exact
    and LTI adjoints), the Gauss-Newton Jacobian, the LTI impulse response h, the next trial
    step."""

    u: Tensor
    L: float
    e: Tensor
    g: Tensor | None
    trial: float
    jac: WindowJacobian | None = None
    h: np.ndarray | None = None


def run_ilc(
    model: torch.nn.Module,
    q_d: np.ndarray,
    u0: np.ndarray | None = None,
    config: IlcConfig | None = None,
    progress: ProgressFn | None = None,
    rest: np.ndarray | None = None,
) -> IlcResult:
    """Refine the input u for the desired trajectory q_d (N, J) rad on the forward model.

    Starts at u0 (default q_d), the robot resting at command `rest` (J,) rad (default q_d(0))
    before t = 0; returns the best u found; `progress(k, error_k)` is called for
    k = 0 (initial error) and after every accepted iteration."""
    cfg = config or IlcConfig()
    t0 = time.perf_counter()
    obj, it = _start(model, q_d, u0, cfg, rest)
    history, steps = [math.sqrt(2 * it.L)], []
    if progress:
        progress(0, history[0])
    reason, converged = "iteration cap", False
    floor_l2 = cfg.floor * math.sqrt(obj.q_d.numel())
    t_iter = time.perf_counter()
    longest = t_iter - t0  # the slowest pass so far: what the next iteration may take
    for k in range(1, cfg.max_iterations + 1):
        if history[-1] <= floor_l2:
            reason, converged = f"error below the floor {cfg.floor} rad RMS", True
            break
        spent = time.perf_counter() - t0
        if cfg.time_budget_s is not None and spent + longest > cfg.time_budget_s:
            reason = f"{TIME_BUDGET}: {cfg.time_budget_s:g} s used up after {k - 1} iterations"
            break
        step, why = _step(obj, it, cfg)
        if step is None:
            reason, converged = why, True
            break
        alpha, it.trial, it.u, it.L, g_new, it.e = step
        if g_new is not None:
            it.g = g_new
        history.append(math.sqrt(2 * it.L))
        steps.append(alpha)
        if progress:
            progress(k, history[-1])
        longest = max(longest, time.perf_counter() - t_iter)
        t_iter = time.perf_counter()
        rel = (history[-2] - history[-1]) / history[-2]
        if rel < cfg.tolerance:
            reason, converged = f"relative decrease {rel:.2e} < tolerance {cfg.tolerance}", True
            break
    return IlcResult(
        u=it.u.double().numpy(), error_history=history, step_history=steps,
        iterations=len(steps), seconds=time.perf_counter() - t0, converged=converged,
        reason=reason, forward_passes=obj.forward_passes, gradient_passes=obj.gradient_passes,
        jacobians=obj.jacobians, next_step=it.trial,
    )  # fmt: skip


def _start(
    model: torch.nn.Module,
    q_d: np.ndarray,
    u0: np.ndarray | None,
    cfg: IlcConfig,
    rest: np.ndarray | None,
) -> tuple[_Objective, _Iterate]:
    """The objective and the first iterate (checked inputs, the first error and gradient)."""
    T, J = _check_model(model)
    q_d = _as_traj(q_d, J, T, "desired")
    u_np = q_d.copy() if u0 is None else _as_traj(u0, J, T, "initial")
    if u_np.shape != q_d.shape:
        raise ValueError(f"initial {u_np.shape} and desired {q_d.shape} must have the same shape")
    rest = q_d[0].copy() if rest is None else np.asarray(rest, dtype=np.float64)
    obj = _Objective(model, q_d, error_weights(len(q_d), T, cfg.start_weight), rest, cfg.chunk)
    u = torch.as_tensor(u_np, dtype=_dtype(model))
    if cfg.adjoint == "exact":
        L, g, e = obj.gradient(u)
        return obj, _Iterate(u, L, e, g, cfg.initial_step)
    L, e = obj.error(u)
    h = identify_impulse_response(model, rest) if cfg.adjoint == "lti" else None
    return obj, _Iterate(u, L, e, None, cfg.initial_step, h=h)


def _step(obj: _Objective, it: _Iterate, cfg: IlcConfig) -> tuple[Step | None, str]:
    """The next accepted step of the configured adjoint, or (None, why the run converged)."""
    local_minimum = "no descent along the direction (local minimum)"
    if cfg.adjoint == "exact":
        step = _armijo_step(obj, it.u, it.g, it.L, -float((it.g * it.g).sum()), it.trial, cfg)
        return step, local_minimum
    if cfg.adjoint != "gauss-newton":  # approximate gradient: the time-reversed LTI adjoint
        w_e = (obj.w * it.e).double().numpy()
        g = torch.as_tensor(lti_adjoint(it.h, w_e), dtype=it.u.dtype)
        it.g = g
        return _lti_step(obj, it.u, g, it.L, it.e, it.h, it.trial, cfg), local_minimum
    fresh = it.jac is None
    if fresh:  # in iteration 1, so that the time budget sees its cost
        it.jac = obj.jacobian(it.u, cfg.jacobian_stride)
    d, L_lin = _gauss_newton_direction(obj, it.jac, it.e, cfg)
    rel = 1.0 - math.sqrt(L_lin / it.L) if it.L > 0 else 0.0
    if rel < cfg.tolerance:  # the linearised model's prediction: measured within 0.1 % of
        # the model after the first step, so the forward pass is not spent
        return None, f"predicted relative decrease {rel:.2e} < tolerance {cfg.tolerance}"
    step = _gauss_newton_step(obj, it.u, d, it.L, cfg)
    if step is None and not fresh:  # u moved away from where J was taken
        it.jac = obj.jacobian(it.u, cfg.jacobian_stride)
        d = _gauss_newton_direction(obj, it.jac, it.e, cfg)[0]
        step = _gauss_newton_step(obj, it.u, d, it.L, cfg)
    return step, local_minimum


Step = tuple[float, float, Tensor, float, Tensor | None, Tensor]
# (alpha taken, next trial alpha, u_new, L_new, gradient at u_new or None, error at u_new)


def _armijo_step(
    obj: _Objective, u: Tensor, d: Tensor, L0: float, slope: float, a: float, cfg: IlcConfig
) -> Step | None:
    """Exact-gradient line search, one forward+backward pass per trial: try alpha = a (the
    minimiser predicted by the previous iteration), accept on sufficient decrease (Armijo),
    else move to the minimiser of the parabola through L(0), L'(0) = slope and L(a). The
    accepted trial's parabola predicts the next alpha, so no pass is spent on probing."""
    for _ in range(cfg.max_backtracks + 1):
        u_new = u - a * d
        L1, g1, e1 = obj.gradient(u_new)
        c = 2.0 * (L1 - L0 - slope * a) / (a * a)  # curvature along d, rad^2 / alpha^2
        a_star = -slope / c if c > 0 else 4.0 * a
        armijo = L0 + 1e-4 * a * slope  # sufficient decrease (slope < 0)
        if armijo >= L1:
            return a, float(np.clip(a_star, a / 4, 4 * a)), u_new, L1, g1, e1
        a = float(np.clip(a_star, 0.1 * a, 0.5 * a))
    return None


def _gauss_newton_direction(
    obj: _Objective, jac: WindowJacobian, e: Tensor, cfg: IlcConfig
) -> tuple[Tensor, float]:
    """(d, L_lin): the Gauss-Newton step for the error e (N, J) and the objective the
    linearised model predicts after it, 1/2 |e - J d|_w^2 (<= L: CG from d = 0 descends)."""
    d = solve(jac, e, obj.w, cfg.damping, cfg.cg_iterations)
    r = e.double() - jac.matvec(d)
    return d.to(e.dtype), 0.5 * float((obj.w.double() * r * r).sum())


def _gauss_newton_step(
    obj: _Objective, u: Tensor, d: Tensor, L0: float, cfg: IlcConfig
) -> Step | None:
    """u - alpha d, alpha = 1 (what the linearised model predicts), halved until L decreases;
    forward passes only."""
    a = 1.0
    for _ in range(cfg.max_backtracks + 1):
        u_new = u - a * d
        L1, e1 = obj.error(u_new)
        if L1 < L0:
            return a, 1.0, u_new, L1, None, e1
        a *= 0.5
    return None


def _lti_step(
    obj: _Objective,
    u: Tensor,
    d: Tensor,
    L0: float,
    e: Tensor,
    h: np.ndarray,
    a1: float,
    cfg: IlcConfig,
) -> Step | None:
    """LTI variant: alpha minimising the linearised error |e - alpha G d|_w^2 in closed form
    (numpy, no model pass), checked with one forward pass; the parabolic search otherwise."""
    Gd = lti_response(h, d.double().numpy())
    w = obj.w.double().numpy()
    en = e.double().numpy()
    den = float((w * Gd * Gd).sum())
    if den > 0:
        a = float((w * en * Gd).sum()) / den
        if a > 0:
            u_new = u - a * d
            La, ea = obj.error(u_new)
            if La < L0:
                return a, a, u_new, La, None, ea
    return _parabolic_step(obj, u, d, L0, a1, cfg)


def _parabolic_step(
    obj: _Objective, u: Tensor, d: Tensor, L0: float, a1: float, cfg: IlcConfig
) -> Step | None:
    """Derivative-free line search for the approximate (LTI) direction, forward passes only:
    the parabola through L(0), L(a1), L(2 a1), then its minimiser, halving if none descends."""
    L1, e1 = obj.error(u - a1 * d)
    L2, _ = obj.error(u - 2 * a1 * d)
    c = (L2 - 2 * L1 + L0) / (2 * a1 * a1)
    b = (L1 - L0) / a1 - c * a1
    a_star = -b / (2 * c) if c > 0 else (2 * a1 if L2 < L1 else 0.5 * a1)
    a_star = float(np.clip(a_star, a1 / 8, a1 * 8))  # trust the parabola only so far
    Ls, es = obj.error(u - a_star * d)
    if Ls < L0 and Ls <= L1:
        return a_star, a_star, u - a_star * d, Ls, None, es
    if L1 < L0:
        return a1, a1, u - a1 * d, L1, None, e1
    a = min(a1, a_star)
    for _ in range(cfg.max_backtracks):
        a *= 0.5
        La, ea = obj.error(u - a * d)
        if La < L0:
            return a, a, u - a * d, La, None, ea
    return None
