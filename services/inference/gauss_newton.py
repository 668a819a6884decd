"""Gauss-Newton steps for the model-based ILC (`ilc.py`, adjoint "gauss-newton").

The windowed forward model y(u) (row t from the commands u(t-T+1 .. t), see `ilc.rest_windows`)
has a block lower-banded Jacobian: dy_t/du_s (J x J) is nonzero only for t-T < s <= t. Its
rows for output t are the window Jacobian A_t = dy_t/d(window t) (J x T J). A Gauss-Newton step
solves the linearised least-squares problem

    d = argmin |e - J d|_w^2 + mu^2 |d|^2,   i.e.  (J^T W J + mu^2 I) d = J^T W e,

and u - d is the next input. Why: steepest descent (the exact adjoint) multiplies each error
component by (1 - alpha gain^2) per iteration, so what the model passes weakly (the first T
rows, whose windows are mostly the fixed rest before t = 0, and the fast components of a
low-pass joint) takes tens of iterations; a Gauss-Newton step divides by the gain instead.
Measured (bench ilc, 2500 steps): two steps on a Jacobian frozen at u = q_d reach what 50
exact-adjoint iterations reach (numbers in `ilc.IlcConfig`).

Cost, in model passes: `WindowJacobian.at` computes the exact A_t by reverse mode (one forward
and J backward passes per batch of windows) only at knots every `stride` rows and interpolates
linearly in between: a trajectory's pose and speed change little within `stride` / 100 Hz s,
and an interpolated A_t only makes the step a little less exact (the loop checks every step on
the model). Measured (bench ilc): knots every 10, 25 or 50 rows, with or without exact
Jacobians at every row of the first T (whose windows reach before t = 0), give the same error
to 3 digits after two steps; at stride 25 the Jacobian costs about one forward pass. The linear
system is then solved without the model: conjugate gradients with products by J and J^T
(batched matrix products per knot segment) and the LTI approximation's circulant inverse as
preconditioner.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from services.inference.memory import (
    decay,
    memory_average,
    memory_change,
    memory_change_adjoint,
)


def window_jacobians(model: torch.nn.Module, windows: Tensor, chunk: int = 256) -> Tensor:
    """A (M, J, T D): A[m, i] = d y_i / d windows[m] (flattened T x D, time-major) for the
    windows (M, T, D) rad, in the windows' dtype. One forward pass per chunk and J backward passes
    through its graph, one per output joint (measured 2.4x faster than one pass over J
    copies of the windows, whose activations outgrow the cache); the model's weights need
    no gradient and are frozen meanwhile."""
    M, T, D = windows.shape  # D: J, or J + K J with the slow-past channels
    J = int(model.config.joints)
    out = windows.new_empty(M, J, T * D)
    trainable = [p for p in model.parameters() if p.requires_grad]
    for p in trainable:
        p.requires_grad_(False)
    try:
        for i in range(0, M, chunk):
            w = windows[i : i + chunk].detach().requires_grad_(True)
            y = model(w)
            cot = torch.zeros_like(y)
            for j in range(J):
                cot.zero_()
                cot[:, j] = 1.0
                (g,) = torch.autograd.grad(y, w, grad_outputs=cot, retain_graph=j < J - 1)
                out[i : i + len(w), j] = g.reshape(len(w), T * D)
    finally:
        for p in trainable:
            p.requires_grad_(True)
    return out


class WindowJacobian:
    """J = dy/du of the windowed model at one u, as products (not a matrix).

    `knots` (K+1, J, T J): exact window Jacobians at rows `positions` (K+1,), row k * stride
    clamped to N-1; row k * stride + i (0 <= i < stride) interpolates knots k and k+1
    linearly. Columns of A_t that fall before t = 0 (the fixed rest) are ignored."""

    def __init__(
        self,
        knots: Tensor,
        positions: list[int],
        N: int,
        stride: int,
        T: int | None = None,
        memory_s: tuple[float, ...] = (),
        rate_hz: float = 100.0,
    ):
        self.N, self.stride = N, stride
        self.J = J = knots.shape[1]
        self.T = T = T or knots.shape[2] // J
        self.D = D = knots.shape[2] // T  # input columns per sample: J, + K J slow past
        self.K = K = len(positions) - 1  # segments between knots
        self.knots = knots
        # With slow-past channels the window holds x = [u, m_1(u), ..] (memory.py): linear
        # in u, so J v = A x(v) with x(v) the averages of v starting at 0 (the rest does not
        # move) and J^T r = x^T (A^T r), x^T the same averages run backwards in time.
        self.memory_s, self.rate_hz = tuple(memory_s), float(rate_hz)
        # the same with the taps in reverse (column block k multiplies x(t - k)), for J^T:
        # its overlap-add is then a view with positive strides (see rmatvec)
        self._knots_r = knots.view(-1, J, T, D).flip(2).reshape(knots.shape)
        self.rows = K * stride  # rows computed (>= N: the last segment is zero-padded)
        p = torch.tensor(positions, dtype=torch.float64)
        t = torch.arange(K * stride, dtype=torch.float64).view(K, stride)
        width = (p[1:] - p[:-1]).clamp_min(1.0)[:, None]
        frac = ((t - p[:-1, None]) / width).clamp(0.0, 1.0)[:, :, None]  # (K, s, 1)
        self.dtype = knots.dtype  # products in the model's dtype: float32 halves their memory
        # traffic, and CG to ~1e-3 needs no more (the Jacobian itself is float32 there)
        self.frac = frac.to(self.dtype)
        # J^T's per-row window gradients, T - 1 zero rows past the end (never written)
        self._g = knots.new_zeros(self.rows + T - 1, T * D)

    @staticmethod
    def at(
        model: torch.nn.Module,
        windows: Tensor,
        stride: int = 25,
        chunk: int = 512,
    ) -> WindowJacobian:
        """The Jacobian at the windows (N, T, D) of one input u (`ilc.rest_windows`, with the
        model's slow-past channels if it has them)."""
        N, T = windows.shape[0], windows.shape[1]
        K = max(1, math.ceil(N / stride))
        positions = [min(k * stride, N - 1) for k in range(K + 1)]
        cfg = model.config
        return WindowJacobian(window_jacobians(model, windows[positions], chunk), positions,
                              N, stride, T, cfg.memory_s, cfg.rate_hz)  # fmt: skip

    def _inputs(self, v: Tensor) -> Tensor:
        """x(v) (N, D): the window columns' change for an input change v (N, J)."""
        return memory_change(v, self.memory_s, self.rate_hz)

    def _inputs_adjoint(self, g: Tensor) -> Tensor:
        """x^T g: (N, D) -> (N, J), the adjoint of `_inputs`."""
        return memory_change_adjoint(g, self.memory_s, self.rate_hz) if self.memory_s else g

    def matvec(self, v: Tensor) -> Tensor:
        """J v: the model's output change (N, J) for an input change v (N, J) (`dtype`)."""
        T, D, K, s = self.T, self.D, self.K, self.stride
        x = self._inputs(v.to(self.dtype))
        # windows of x, zero before t = 0 (the rest does not move) and past the end
        padded = torch.cat([x.new_zeros(T - 1, D), x, x.new_zeros(self.rows - self.N, D)])
        w = padded.unfold(0, T, 1).transpose(1, 2).reshape(K, s, T * D)
        y0 = torch.bmm(w, self.knots[:-1].transpose(1, 2))
        y1 = torch.bmm(w, self.knots[1:].transpose(1, 2))
        return torch.lerp(y0, y1, self.frac).view(self.rows, self.J)[: self.N]

    def rmatvec(self, r: Tensor) -> Tensor:
        """J^T r: the adjoint, (N, J) -> (N, J) (`dtype`)."""
        T, J, K, s = self.T, self.J, self.K, self.stride
        r = r.to(self.dtype)
        rb = torch.cat([r, r.new_zeros(self.rows - self.N, J)])
        rb = rb.view(K, s, J)
        g = self._g  # row t, block k: d(r . y_t) / du(t - k)
        D = self.D
        gb = g[: self.rows].view(K, s, T * D)
        rf = rb * self.frac
        torch.bmm(rf, self._knots_r[1:], out=gb)
        gb.baddbmm_(rb - rf, self._knots_r[:-1])
        # the adjoint of the windowing, overlap-add: out(t) = sum_k g(t + k, block k), a view
        st = g.stride(0)
        return self._inputs_adjoint(g.as_strided((self.N, T, D), (st, st + D, 1)).sum(1))

    def preconditioner(self, mu: float) -> Callable[[Tensor], Tensor]:
        """`circulant_inverse` of `mean_taps` for damping mu (kept for the next step)."""
        if getattr(self, "_precond", (None,))[0] != mu:
            self._precond = (mu, circulant_inverse(self.mean_taps(), self.N, mu))
        return self._precond[1]

    def mean_taps(self) -> Tensor:
        """h (T, J, J), h[k] = dy_t/du_(t-k) averaged over the knots: the LTI approximation
        along this trajectory, for the preconditioner."""
        J, T = self.J, self.T
        taps = self._knots_r.mean(0).view(J, T, self.D).permute(1, 0, 2)  # (T, J, D)
        if not self.memory_s:
            return taps
        # Through a slow-past channel, u(t - k) acts for seconds: its taps convolved with the
        # average's kernel, over the whole trajectory (the preconditioner's circulant is as
        # long anyway).
        h = taps.new_zeros(self.N + T, J * J)
        h[:T] = taps[:, :, :J].reshape(T, J * J)
        for k, a in enumerate(decay(self.memory_s, self.rate_hz)):
            channel = taps.new_zeros(self.N + T, J * J)
            channel[:T] = taps[:, :, (k + 1) * J : (k + 2) * J].reshape(T, J * J)
            h += memory_average(channel, float(a))
        return h.view(-1, J, J)


def circulant_inverse(h: Tensor, N: int, mu: float) -> Callable[[Tensor], Tensor]:
    """x -> (H^T H + mu^2 I)^-1 x for the FIR filter h (K, J, J) over N rows, approximated as
    circulant (frequency by frequency, zero padding to a power of 2 >= N + K): the
    preconditioner of `solve`."""
    K, J = h.shape[0], h.shape[1]
    M = 1 << math.ceil(math.log2(N + K))
    Hf = torch.fft.rfft(h.double(), n=M, dim=0)  # (F, J, J)
    HH = Hf.conj().transpose(1, 2) @ Hf
    # inverted in double (condition up to 1 / mu^2), applied in h's precision
    P = torch.linalg.inv(HH + mu * mu * torch.eye(J, dtype=HH.dtype)).to(Hf.dtype)
    if h.dtype != torch.float64:
        P = P.to(torch.complex64)

    def apply(x: Tensor) -> Tensor:
        X = torch.fft.rfft(x, n=M, dim=0)  # (F, J)
        return torch.fft.irfft((P @ X[:, :, None])[:, :, 0], n=M, dim=0)[:N]

    return apply


def solve(
    jac: WindowJacobian,
    e: Tensor,
    w: Tensor,
    mu: float,
    iterations: int = 15,
    rtol: float = 1e-3,
) -> Tensor:
    """d (N, J) minimising |e - J d|_w^2 + mu^2 |d|^2 for the error e (N, J) and row weights
    w (N, 1): preconditioned conjugate gradients on the normal equations, at most
    `iterations`, until the residual falls below `rtol` of J^T W e."""
    e, w = e.to(jac.dtype), w.to(jac.dtype)
    b = jac.rmatvec(w * e)
    precond = jac.preconditioner(mu)
    x = torch.zeros_like(b)
    r = b.clone()
    z = precond(r)
    p = z.clone()
    rz = float((r * z).sum())
    b_norm = float(b.norm())
    for _ in range(iterations):
        Ap = jac.rmatvec(w * jac.matvec(p)) + mu * mu * p
        pAp = float((p * Ap).sum())
        if not pAp > 0:
            break
        a = rz / pAp
        x.add_(p, alpha=a)
        r.sub_(Ap, alpha=a)
        if float(r.norm()) <= rtol * b_norm:
            break
        z = precond(r)
        rz_new = float((r * z).sum())
        p = z.add(p, alpha=rz_new / rz)
        rz = rz_new
    return x
