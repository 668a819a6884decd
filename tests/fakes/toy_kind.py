"""A toy inverse model kind from outside the tree: one module and one `register_kind` entry,
as a new kind (a transformer, say) would be added. Loaded in a process by naming this module
in FLEXTRACK_MODEL_KINDS (services/inference/kinds.py), as tests/test_model_kinds.py does.

The model is a per-joint lead filter, q_f(t) = q_d(t) + a_j (q_d(t+1) - q_d(t-1)) / 2 + b_j,
fitted by least squares on the training trajectories (response -> command, as the inverse
kinds are): small, closed form, and better than "output = input" on a lagging arm.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from services.inference.kind_registry import ModelKind, register_kind
from services.inference.models import CheckpointMeta, ModelConfig, Normalisation, centered_windows
from services.inference.splits import split_by_trajectory
from shared.dataset import Dataset

NAME = "toy"
WINDOW = 3  # q(t-1), q(t), q(t+1): one sample of lookahead in the stream


class ToyLead(nn.Module):
    """window (B, 3, J) rad -> q_f (B, J) rad."""

    def __init__(self, config: ModelConfig, normalisation: Normalisation | None = None) -> None:
        super().__init__()
        self.config = config
        self.lead = nn.Parameter(torch.zeros(config.joints, dtype=torch.float64))
        self.bias = nn.Parameter(torch.zeros(config.joints, dtype=torch.float64))

    def forward(self, window: Tensor) -> Tensor:
        x = window.double()
        a = self.config.window // 2
        y = x[:, a] + self.lead * (x[:, a + 1] - x[:, a - 1]) / 2 + self.bias
        return y.to(window.dtype)

    def normalisation(self) -> Normalisation:
        return Normalisation.identity(self.config.joints)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _default(joints: int) -> ModelConfig:
    return ModelConfig(NAME, joints, WINDOW, hidden=1, layers=1, dropout=0.0, linear_skip=False)


def _pairs(model: ToyLead, q: np.ndarray, q_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lead feature, residual) per sample and joint for one trajectory."""
    w = centered_windows(torch.as_tensor(q), model.config.window).numpy()
    return (w[:, 2] - w[:, 0]) / 2, q_d - w[:, 1]


def fit_toy(
    dataset: Dataset, window: int, test_fraction: float, seed: int, memory_s=None
) -> tuple[ToyLead, CheckpointMeta]:
    """Least squares per joint on the training trajectories; MSEs on the held-out ones."""
    trajs = {t.id: t for t in dataset.load_arrays()}
    train_ids, test_ids = split_by_trajectory(list(trajs), test_fraction, seed)
    joints = len(dataset.robot.joint_names)
    model = ToyLead(_default(joints))
    pairs = [_pairs(model, trajs[i].q, trajs[i].q_d) for i in train_ids]
    d, r = (np.concatenate([p[k] for p in pairs]) for k in (0, 1))
    for j in range(joints):
        A = np.stack([d[:, j], np.ones(len(d))], axis=1)
        (lead, bias), *_ = np.linalg.lstsq(A, r[:, j], rcond=None)
        with torch.no_grad():
            model.lead[j], model.bias[j] = float(lead), float(bias)

    def mse(ids: list[str]) -> tuple[float, float]:
        """(model MSE, "output = input" MSE), rad^2."""
        lead, bias = model.lead.detach().numpy(), model.bias.detach().numpy()
        pairs = [_pairs(model, trajs[i].q, trajs[i].q_d) for i in ids]
        err = np.concatenate([lead * d_ + bias - r_ for d_, r_ in pairs])
        base = np.concatenate([r_ for _, r_ in pairs])
        return float(np.mean(err**2)), float(np.mean(base**2))

    (train_mse, _), (test_mse, baseline) = mse(train_ids), mse(test_ids)
    meta = CheckpointMeta(
        config=model.config, joint_names=dataset.robot.joint_names,
        arm_fingerprint=dataset.robot.arm_fingerprint, dataset_fingerprint=dataset.fingerprint(),
        train_mse=train_mse, test_mse=test_mse, iterations=0, baseline_test_mse=baseline,
        test_trajectories=tuple(test_ids), parameters=model.parameter_count(),
    )  # fmt: skip
    return model.eval(), meta


KIND = register_kind(
    ModelKind(
        NAME, "inverse", _default, ToyLead, fit=fit_toy, dtype=torch.float64, streamable=True,
        title="Toy lead + feedback", color="tab:pink", summary="a per-joint lead filter (test)",
    )
)  # fmt: skip
