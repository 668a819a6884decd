"""A compiled evaluator of the inverse model for ONE window: the streaming filter's hot path.

torch's GRU costs ~9 us per cell step at batch 1 (dispatch overhead, not arithmetic): a
2-layer bidirectional GRU over T = 50 is 200 steps, ~2 ms per sample. The model is tiny
(H = 16 at paper scale: ~3000 multiply-adds per cell step), so what costs is the interpreter,
not the arithmetic. A numpy version of the recurrence (about 20 array calls per step) took
0.75 ms per window back to back and 1.6 ms paced at 100 Hz, when the interpreter's and
numpy's code have left the CPU caches between samples (measured 2026-12-15, quiet machine).
Here the recurrence runs in one numba-compiled call per window (the emulator's SEA
integrator is compiled the same way, `cache=True`: once per machine); what is left in Python
is the normalisation and the head, a dozen array calls.

It reimplements `InverseBiGRU.forward` (normalisation, residual anchor, GRU, head), so it is
only used after `build()` has checked it against the torch model on random windows; if the
model class changes and they disagree, `build()` returns None and the caller keeps torch.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from numba import njit

log = logging.getLogger("flextrack.inference.fast")


@njit(cache=True)
def _gru_direction(x, w_ih_t, w_hh_t, b_ih, b_hh, reverse, out, col):  # pragma: no cover (jit)
    """One GRU direction over x (T, D), torch's equations and gate order (r, z, n), with
    transposed weights w_ih_t (D, 3H), w_hh_t (H, 3H): every inner loop is an independent
    multiply-add over the 3H gates, which the compiler vectorises. Writes h(t) (H,) into
    out[t, col:col + H]."""
    T, D = x.shape
    H = w_hh_t.shape[0]
    h = np.zeros(H)
    gi = np.empty(3 * H)
    gh = np.empty(3 * H)
    for step in range(T):
        t = T - 1 - step if reverse else step
        gi[:] = b_ih
        for j in range(D):
            xj = x[t, j]
            for i in range(3 * H):
                gi[i] += w_ih_t[j, i] * xj
        gh[:] = b_hh
        for j in range(H):
            hj = h[j]
            for i in range(3 * H):
                gh[i] += w_hh_t[j, i] * hj
        for i in range(H):
            r = 1.0 / (1.0 + np.exp(-(gi[i] + gh[i])))
            z = 1.0 / (1.0 + np.exp(-(gi[H + i] + gh[H + i])))
            n = np.tanh(gi[2 * H + i] + r * gh[2 * H + i])
            h[i] = n + z * (h[i] - n)  # h[i] is read only here: in place is safe
            out[t, col + i] = h[i]


@njit(cache=True, nogil=True)  # the stream's drain thread runs meanwhile
def _bigru(x, weights):  # pragma: no cover (jit)
    """The stacked bidirectional GRU over one window x (T, D0): the final states
    [h_fwd(T-1), h_bwd(0)] (2H,) of the last layer. `weights` holds, per layer and direction
    (forward, then reverse), w_ih^T (D, 3H), w_hh^T (H, 3H), b_ih (1, 3H), b_hh (1, 3H)."""
    T = x.shape[0]
    H = weights[1].shape[0]
    layers = len(weights) // 8
    out = np.empty((T, 2 * H))
    for layer in range(layers):
        src = x if layer == 0 else out.copy()
        for d in range(2):
            k = 8 * layer + 4 * d
            _gru_direction(src, weights[k], weights[k + 1], weights[k + 2].ravel(),
                           weights[k + 3].ravel(), d == 1, out, d * H)  # fmt: skip
    final = np.empty(2 * H)
    final[:H] = out[T - 1, :H]
    final[H:] = out[0, H:]
    return final


class FastBiGRUWindow:
    """q_f(t) from one centred window (T, input_width) rad, in float64 numpy."""

    def __init__(self, model: torch.nn.Module) -> None:
        gru = model.gru
        if not (gru.bidirectional and gru.batch_first and gru.bias):
            raise ValueError("needs a batch-first bidirectional GRU with biases")
        sd = {k: v.detach().double().cpu().numpy() for k, v in gru.state_dict().items()}
        # one tuple of 2-D arrays, weights transposed, biases as (1, 3H): numba then sees a
        # uniform tuple
        self.weights = tuple(
            np.ascontiguousarray(sd[f"{name}_l{layer}{suffix}"].reshape(3 * gru.hidden_size, -1).T)
            for layer in range(gru.num_layers)
            for suffix in ("", "_reverse")
            for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
        )
        buf = {k: v.detach().double().cpu().numpy() for k, v in model.named_buffers()}
        self.in_mean, self.in_std = buf["in_mean"], buf["in_std"]
        self.rel_std, self.out_mean, self.out_std = buf["rel_std"], buf["out_mean"], buf["out_std"]
        self.mem_std = buf["mem_std"]  # the slow-past channels' scale (empty without memory)
        self.joints = int(model.config.joints)
        self.channels = len(model.config.memory_s)
        self.anchor = model.anchor_index()
        self.residual = bool(model.config.residual)
        self.head_W = model.head.weight.detach().double().numpy().T.copy()
        self.head_b = model.head.bias.detach().double().numpy()
        skip = getattr(model, "skip", None)  # the linear FIR term over the relative window
        self.skip_W = None if skip is None else skip.weight.detach().double().numpy().T.copy()
        self.skip_b = None if skip is None else skip.bias.detach().double().numpy()

    def __call__(self, window: np.ndarray) -> np.ndarray:
        raw = window[:, : self.joints]
        a = raw[self.anchor]
        relative = (raw - a) / self.rel_std
        mem = (window[:, self.joints :] - np.tile(a, self.channels)) / self.mem_std
        x = np.concatenate([(raw - self.in_mean) / self.in_std, relative, mem], axis=1)
        y = _bigru(x, self.weights) @ self.head_W + self.head_b
        if self.skip_W is not None:
            skip_in = np.concatenate([relative.reshape(-1), mem[0]])
            y = y + skip_in @ self.skip_W + self.skip_b
        offset = a if self.residual else 0.0
        return offset + self.out_mean + self.out_std * y

    @classmethod
    def build(cls, model: torch.nn.Module, tol: float = 1e-5) -> FastBiGRUWindow | None:
        """The fast evaluator if it reproduces `model` to `tol` rad on random windows around
        the model's input range, else None (logged)."""
        try:
            fast = cls(model)
            T, D = model.config.window, model.config.input_width
            rng = np.random.default_rng(0)
            reps = D // model.config.joints
            mean, std = np.tile(fast.in_mean, reps), np.tile(fast.in_std, reps)
            windows = mean + std * rng.normal(size=(4, T, D))
            with torch.inference_mode():
                ref = model(torch.as_tensor(windows, dtype=next(model.parameters()).dtype))
            err = max(
                float(np.abs(fast(w) - r).max())
                for w, r in zip(windows, ref.double().numpy(), strict=True)
            )
        except (AttributeError, KeyError, ValueError, RuntimeError) as exc:
            log.info("fast BiGRU path unavailable (%s): using torch", exc)
            return None
        if err > tol:
            log.warning("fast BiGRU path disagrees with the model by %.2e rad: using torch", err)
            return None
        return fast
