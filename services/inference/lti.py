"""The paper's LTI approximation of the learned forward model, for its ILC variant.

G (the model linearised at rest) is an FIR filter: y(t) = sum_k h(k) u(t-k), k = 0..T, because a
window holds T samples. `identify_impulse_response` measures h on the model by finite
differences; `lti_response` applies G, `lti_adjoint` its adjoint G* (time-reversed
convolution with the transposed taps), as in u^{k+1} = u^k - alpha G* e (paper eq. ILC).
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from services.inference.kind_registry import role_of
from services.inference.models import forward_windows


def _window_joints(model: torch.nn.Module) -> tuple[int, int]:
    cfg = getattr(model, "config", None)
    if role_of(model) != "forward":
        raise ValueError(f"the LTI fit needs a forward model (kind 'forward'), got {cfg}")
    if cfg.memory_s:  # its T + 1 taps would cut the seconds the slow-past channels hold
        raise ValueError("the LTI fit needs a forward model without slow-past channels")
    return int(cfg.window), int(cfg.joints)


def identify_impulse_response(
    model: torch.nn.Module, rest: np.ndarray, eps: float = 1e-3
) -> np.ndarray:
    """h (T+1, J, J): h[k][i, j] = d y_i(t) / d u_j(t-k) at rest at `rest` (J,) rad, by central
    finite differences on a float64 copy of the model. A window holds T samples, so k = 0..T
    covers the model's whole memory whichever row convention the windows use."""
    T, J = _window_joints(model)
    m = copy.deepcopy(model).double().eval()
    N = 2 * T + 1
    base = np.tile(np.asarray(rest, dtype=np.float64), (N, 1))
    batch = np.repeat(base[None], 2 * J, axis=0)  # (2J, N, J): +eps and -eps per input joint
    for j in range(J):
        batch[2 * j, T, j] += eps
        batch[2 * j + 1, T, j] -= eps
    with torch.inference_mode():
        w = forward_windows(torch.as_tensor(batch), T).reshape(2 * J * N, T, J)
        y = m(w).reshape(2 * J, N, J).numpy()
    h = np.empty((T + 1, J, J))
    for j in range(J):
        h[:, :, j] = (y[2 * j, T:] - y[2 * j + 1, T:]) / (2 * eps)
    return h


def lti_response(h: np.ndarray, du: np.ndarray) -> np.ndarray:
    """(G du)(t) = sum_k h(k) du(t-k), du = 0 before t = 0: the linearised output change for
    an input change du (N, J) rad (the rest before the trajectory is fixed)."""
    K, J = h.shape[0], du.shape[1]
    padded = np.vstack([np.zeros((K - 1, J)), du])
    past = np.lib.stride_tricks.sliding_window_view(padded, K, axis=0)  # (N, J, K): du(t-K+1+k)
    return np.einsum("njk,kij->ni", past[:, :, ::-1], h)


def lti_adjoint(h: np.ndarray, error: np.ndarray) -> np.ndarray:
    """(G* e)(t) = sum_k h(k)^T e(t+k): the time-reversed convolution, (N, J) rad."""
    K, J = h.shape[0], error.shape[1]
    padded = np.vstack([error, np.zeros((K - 1, J))])
    future = np.lib.stride_tricks.sliding_window_view(padded, K, axis=0)  # (N, J, K): e(t+k)
    return np.einsum("njk,kji->ni", future, h)
