"""The slow past of a trajectory as a few extra channels: causal exponential averages.

    x_aug = with_memory(x, taus_s=(0.5, 1.5, 4.0), rate_hz=100.0)   # (N, J) -> (N, J + 3 J)
    bank = MemoryBank(taus_s, rate_hz, joints=7)                     # the same, one sample
    row = bank.push(x_t)                                             # at a time (streaming)

Why: Baxter's position mode corrects gravity and payload error through a low-passed integral
effort that acts like a critically damped double pole near 0.1 Hz (about 1.6 s; issue 23),
so the command that produced a response depends on seconds of its past, while the models'
window spans 0.5 s. An exponential average m_k(t) = a_k m_k(t - 1) + (1 - a_k) x(t),
a_k = exp(-1 / (tau_k rate)), carries that past in one number per joint and time constant,
costs nothing in a stream (one multiply-add per sample) and adds no delay. The models see
m_k - x(anchor): where the recent past was, relative to now.

Start: the averages start at the first sample (the arm at rest there before the trajectory,
as every trajectory and stream here starts), i.e. m_k(-1) = x(0). Edge padding of a window
repeats the first / last augmented row, so the padded past has the same averages.
"""

from __future__ import annotations

import numpy as np
import torch

MAX_TAU_S = 60.0  # longer than any trajectory's memory is worth; bounds checkpoint input


def check_taus(taus_s: tuple[float, ...]) -> tuple[float, ...]:
    """The time constants (s) as a sorted tuple; ValueError for non-positive or huge ones."""
    taus = tuple(float(t) for t in taus_s)
    for t in taus:
        if not 0.0 < t <= MAX_TAU_S:
            raise ValueError(f"memory time constants must be in (0, {MAX_TAU_S}] s, got {t}")
    return taus


def decay(taus_s: tuple[float, ...], rate_hz: float) -> np.ndarray:
    """a_k per time constant (K,)."""
    return np.exp(-1.0 / (np.asarray(check_taus(taus_s), dtype=float) * float(rate_hz)))


def with_memory(x: np.ndarray, taus_s: tuple[float, ...], rate_hz: float) -> np.ndarray:
    """x (N, J) -> (N, J + K J): the samples, then the K averages of every joint (k-major:
    columns J + k J + j)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) < 1:
        raise ValueError(f"expected a trajectory (N >= 1, J), got {x.shape}")
    if not taus_s:
        return x
    return with_memory_torch(torch.from_numpy(x), taus_s, rate_hz).numpy()


def with_memory_torch(x: torch.Tensor, taus_s: tuple[float, ...], rate_hz: float) -> torch.Tensor:
    """`with_memory` in torch, differentiable w.r.t. x (N, J): each average is the causal
    convolution with (1 - a) a^i (by FFT) plus the start term a^(t + 1) x(0), m(-1) = x(0)
    being the arm at rest before the start."""
    if not taus_s:
        return x
    n = x.shape[-2]
    t = torch.arange(n, dtype=torch.float64)
    out = [x]
    for a, m in zip(decay(taus_s, rate_hz), _averages(x, taus_s, rate_hz), strict=True):
        out.append(m + (a ** (t + 1)).to(x.dtype)[:, None] * x[..., :1, :])
    return torch.cat(out, dim=-1)


def memory_average(x: torch.Tensor, a: float) -> torch.Tensor:
    """The causal convolution of x (..., N, J) with (1 - a) a^i (by FFT): the average of a
    signal that was 0 before t = 0."""
    n = x.shape[-2]
    kernel = ((1.0 - a) * a ** torch.arange(n, dtype=torch.float64)).to(x.dtype)
    spectrum = torch.fft.rfft(x, n=2 * n, dim=-2) * torch.fft.rfft(kernel, n=2 * n)[:, None]
    return torch.fft.irfft(spectrum, n=2 * n, dim=-2)[..., :n, :]


def _averages(x: torch.Tensor, taus_s: tuple[float, ...], rate_hz: float) -> list[torch.Tensor]:
    return [memory_average(x, a) for a in decay(taus_s, rate_hz)]


def memory_change(v: torch.Tensor, taus_s: tuple[float, ...], rate_hz: float) -> torch.Tensor:
    """d with_memory / dx applied to a change v (N, J) of x(t >= 0) that leaves the rest
    before t = 0 alone: (N, J + K J). Linear in v (the Gauss-Newton ILC's Jacobian)."""
    return torch.cat([v, *_averages(v, taus_s, rate_hz)], dim=-1) if taus_s else v


def memory_change_adjoint(
    g: torch.Tensor, taus_s: tuple[float, ...], rate_hz: float
) -> torch.Tensor:
    """The adjoint of `memory_change`: (N, J + K J) -> (N, J). A causal filter's adjoint is
    the same filter run backwards in time."""
    J = g.shape[-1] // (1 + len(taus_s))
    out = g[..., :J].clone()
    for k, a in enumerate(decay(taus_s, rate_hz)):
        block = g[..., (k + 1) * J : (k + 2) * J]
        out += memory_average(block.flip(-2), a).flip(-2)
    return out


class MemoryBank:
    """`with_memory` one sample at a time, for streams: push(x_t) returns row t of
    `with_memory` of everything pushed since the last reset()."""

    def __init__(self, taus_s: tuple[float, ...], rate_hz: float, joints: int) -> None:
        self.a = decay(taus_s, rate_hz)[:, None]  # (K, 1)
        self.joints = int(joints)
        self.reset()

    def reset(self) -> None:
        self._m: np.ndarray | None = None  # (K, J)

    def push(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self._m is None:
            self._m = np.tile(x, (len(self.a), 1))
        self._m = self.a * self._m + (1.0 - self.a) * x
        return np.concatenate([x, self._m.ravel()])
