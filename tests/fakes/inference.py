"""Shared helpers for the inference tests: an analytically constructed forward model (a known
FIR flexible-joint response, so ILC's optimum is known), small random GRUs of the real model
classes, smooth test trajectories and checkpoints written with models.save_checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.inference.models import (
    CheckpointMeta,
    ModelConfig,
    build_model,
    forward_windows,
    save_checkpoint,
)

DT = 0.01  # s, the 100 Hz sample period


def fir_response(T: int, J: int = 7, wn: float = 2 * np.pi * 4.0, zeta: float = 0.5) -> np.ndarray:
    """h (T, J, J): h[k] maps command row t-k to response row t (one tick after command t).
    An underdamped 2nd-order lag per joint (a series-elastic joint) truncated to T taps with
    unit DC gain, and a neighbour coupling that acts only during motion
    (its taps sum to zero), so at rest q = u."""
    k = np.arange(1, T + 1) * DT

    def lag(w: float) -> np.ndarray:
        g = np.exp(-zeta * w * k) * np.sin(w * np.sqrt(1 - zeta**2) * k)
        return g / g.sum()

    K = 0.3 * (np.eye(J, k=1) + np.eye(J, k=-1))
    return lag(wn)[:, None, None] * np.eye(J) + (lag(wn) - lag(1.5 * wn))[:, None, None] * K


class FirForwardModel(nn.Module):
    """A forward model with the ForwardGRU contract ((B, T, J) window ending at command row t
    -> response row t)
    built from a known FIR response plus a mild smooth nonlinearity, in float32."""

    def __init__(self, T: int = 20, J: int = 7, nonlinearity: float = 0.2):
        super().__init__()
        self.config = ModelConfig("forward", J, T, hidden=1, layers=1, dropout=0.0)
        h = torch.tensor(fir_response(T, J), dtype=torch.float32)
        self.h = nn.Parameter(h.flip(0))  # row i of a window is u(t-T+1+i): tap k = T-1-i
        self.nonlinearity = nonlinearity

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        lin = torch.einsum("bti,toi->bo", window, self.h)
        return lin + self.nonlinearity * torch.tanh(lin - window[:, -1, :]) * 0.5


def fir_plant(model: FirForwardModel, u: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """The 'true robot' the FIR model describes exactly, in float64 (N, J) rad, resting at
    command `rest` before t = 0."""
    m = FirForwardModel(model.config.window, model.config.joints, model.nonlinearity).double()
    v = torch.as_tensor(np.vstack([rest, u]), dtype=torch.float64)
    with torch.no_grad():
        return m(forward_windows(v, m.config.window)[1:]).numpy()


def smooth_trajectory(rng: np.random.Generator, N: int, J: int = 7, amp: float = 0.4) -> np.ndarray:
    """A band-limited random joint trajectory (rad) that starts and ends at rest."""
    t = np.arange(N) * DT
    q = np.zeros((N, J))
    for _ in range(3):
        f = rng.uniform(0.2, 1.5, J)
        ph = rng.uniform(0, 2 * np.pi, J)
        q += rng.uniform(0.2, 1.0, J) * np.sin(2 * np.pi * f * t[:, None] + ph)
    env = np.sin(np.pi * np.clip(t / t[-1], 0, 1)) ** 2  # rest at both ends
    return amp * q * env[:, None] / 3 + rng.uniform(-0.3, 0.3, J)


def random_model(
    kind: str,
    window: int = 10,
    hidden: int = 8,
    layers: int = 2,
    seed: int = 0,
    memory_s: tuple[float, ...] = (),
):
    """A randomly initialised model of the real class (ForwardGRU / InverseBiGRU), its output
    head and linear skip randomised too (models start them at zero, i.e. at "output = anchor
    sample"); `memory_s`: its slow-past channels."""
    torch.manual_seed(seed)
    cfg = ModelConfig(kind, 7, window, hidden=hidden, layers=layers, dropout=0.0,
                      memory_s=memory_s)  # fmt: skip
    model = build_model(cfg)
    with torch.no_grad():
        for p in model.head.parameters():
            p.normal_(0.0, 0.1)
        if model.skip is not None:  # the FIR term too: the fast path must reproduce it
            for p in model.skip.parameters():
                p.normal_(0.0, 0.01)
    return model.eval()


def write_checkpoint(path: Path, model: torch.nn.Module, arm_fingerprint: str) -> Path:
    meta = CheckpointMeta(
        config=model.config,
        joint_names=tuple(f"left_j{i}" for i in range(model.config.joints)),
        arm_fingerprint=arm_fingerprint,
        dataset_fingerprint="synthetic",
        train_mse=0.0,
        test_mse=1e-6,
        iterations=0,
        robot_model="test",
    )
    return save_checkpoint(path, model, meta)
