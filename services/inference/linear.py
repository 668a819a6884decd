"""The linear inverse baseline: least-squares MIMO FIR over the BRNN's centred window.

    model, meta = fit_linear(dataset)             # seconds, on the same data and split
    save_checkpoint("runs/models/linear.pt", model, meta)
    q_f = brnn_filter(model, q_d)   # served like the BRNN: FilterRequest(model="linear")

It answers the question every learned result must: how much of the gain does a *linear*
filter already get? q_f(t) = sum_k A_k q(t + k - T/2) + sum_m C_m m(t - T/2) + b over the same
T = 50 centred samples (7 joints x 50 taps per output joint) and the same slow-past channels m
the BRNN reads (memory.py: exponential averages of the past at 0.5, 1.5 and 4 s, taken at the
window's first sample), plus a bias, fitted by least squares on the inverse
model's training windows (response window -> command) with the same by-trajectory train/test
split as `train.py`. Internally the window is expressed as (deviation from the centre sample,
centre sample - mean): an invertible reparametrisation of the same model that keeps the normal
equations well conditioned. A ridge of 1e-9 x the mean feature variance only removes the
exact degeneracy (the centre sample's own deviation is always zero); it changes no fit
measurably.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.lib.stride_tricks import sliding_window_view
from torch import Tensor, nn

from services.inference.models import DEFAULT_MEMORY_S, CheckpointMeta, ModelConfig, Normalisation
from services.inference.splits import split_by_trajectory  # one split rule for all models
from shared.dataset import Dataset, TrajectoryData

RIDGE = 1e-9  # relative to the mean feature variance: numerical only


class LinearInverse(nn.Module):
    """window (B, T, J) rad -> q_f (B, J) rad, a linear function of the window."""

    KIND = "linear"
    BIDIRECTIONAL = True

    def __init__(self, config: ModelConfig, normalisation: Normalisation | None = None) -> None:
        if config.kind != self.KIND:
            raise ValueError(f"LinearInverse needs kind 'linear', got {config.kind!r}")
        super().__init__()
        self.config = config
        T, J = config.window, config.joints
        M = config.input_width - J  # the slow-past channels at the window's first sample
        self.fir = nn.Linear(T * J + J + M, J, dtype=torch.float64)
        nn.init.zeros_(self.fir.weight)
        nn.init.zeros_(self.fir.bias)
        self.register_buffer("in_mean", torch.zeros(J, dtype=torch.float64))
        if normalisation is not None:
            self.in_mean.copy_(torch.tensor(normalisation.in_mean, dtype=torch.float64))

    def anchor_index(self) -> int:
        return self.config.window // 2

    def features(self, window: Tensor) -> Tensor:
        """Per window: the deviations from the centre sample, the centre (about the data's
        mean), the slow-past channels at the window's first sample (about the centre); the
        constant is the layer's bias. The fit (`fit_linear`) uses this very function."""
        J = self.config.joints
        K = self.config.input_width // J - 1
        centre = window[:, self.anchor_index(), :J]
        rel = window[:, :, :J] - centre[:, None, :]
        mem = window[:, 0, J:] - centre.repeat(1, K)
        return torch.cat([rel.flatten(1), centre - self.in_mean.to(window.dtype), mem], dim=1)

    def forward(self, window: Tensor) -> Tensor:
        T, D, J = self.config.window, self.config.input_width, self.config.joints
        if window.ndim != 3 or window.shape[1] != T or window.shape[2] != D:
            raise ValueError(f"LinearInverse expects (B, T={T}, {D}), got {tuple(window.shape)}")
        # float64 inside: the taps of a smooth window nearly cancel, float32 would lose them
        y = self.fir(self.features(window.double()))
        return (window[:, self.anchor_index(), :J].double() + y).to(window.dtype)

    def normalisation(self) -> Normalisation:
        J = self.config.joints
        one, zero = (1.0,) * J, (0.0,) * J
        mem = (1.0,) * (self.config.input_width - J)
        return Normalisation(tuple(self.in_mean.tolist()), one, one, zero, one, mem)

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _windows(tr: TrajectoryData, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Centred windows of the response with its slow-past channels (N, T, input_width) and
    the command row each one predicts."""
    T, h = config.window, config.window // 2
    q = config.model_input(tr.q)
    x = np.concatenate([np.repeat(q[:1], h, 0), q, np.repeat(q[-1:], T - h - 1, 0)])
    w = sliding_window_view(x, T, axis=0).transpose(0, 2, 1)  # (N, T, D)
    return w, tr.q_d


def fit_linear(
    dataset: Dataset,
    window: int = 50,
    test_fraction: float = 0.2,
    seed: int = 0,
    memory_s: tuple[float, ...] | None = None,
) -> tuple[LinearInverse, CheckpointMeta]:
    """Least-squares fit on the training trajectories; MSEs (rad^2) on both splits.
    `memory_s`: the slow-past channels' time constants (None: the inverse model's default,
    so the baseline always has the memory the learned models have)."""
    trajs = dataset.load_arrays()
    by_id = {t.id: t for t in trajs}
    train_ids, test_ids = split_by_trajectory([t.id for t in trajs], test_fraction, seed)
    J = len(dataset.robot.joint_names)
    config = ModelConfig(
        kind="linear", joints=J, window=window, hidden=1, layers=1, dropout=0.0,
        residual=True, linear_skip=True,
        memory_s=DEFAULT_MEMORY_S if memory_s is None else tuple(memory_s),
        rate_hz=float(dataset.meta["rate_hz"]),
    )  # fmt: skip
    model = LinearInverse(config)
    mean = np.mean(np.concatenate([by_id[i].q for i in train_ids]), axis=0)
    with torch.no_grad():
        model.in_mean.copy_(torch.as_tensor(mean))
    XtX, XtY = _normal_equations(model, [by_id[i] for i in train_ids])
    n_feat = len(XtX)
    lam = RIDGE * np.trace(XtX) / n_feat
    coef = np.linalg.solve(XtX + lam * np.eye(n_feat), XtY)  # (n_feat, J)
    with torch.no_grad():
        model.fir.weight.copy_(torch.as_tensor(coef[:-1].T))
        model.fir.bias.copy_(torch.as_tensor(coef[-1]))
    model.eval()

    def mse(ids: list[str]) -> tuple[float, float]:
        return _mse(model, [by_id[i] for i in ids])

    train_mse, _ = mse(train_ids)
    test_joints, baseline_joints = _joint_mse(model, [by_id[i] for i in test_ids])
    test_mse, baseline = float(test_joints.mean()), float(baseline_joints.mean())
    meta = CheckpointMeta(
        config=config,
        joint_names=dataset.robot.joint_names,
        arm_fingerprint=dataset.robot.arm_fingerprint,
        dataset_fingerprint=dataset.fingerprint(),
        train_mse=train_mse,
        test_mse=test_mse,
        iterations=0,
        rate_hz=float(dataset.meta["rate_hz"]),
        robot_model=dataset.robot.robot_model,
        dataset_path=str(dataset.root),
        baseline_test_mse=baseline,
        test_trajectories=tuple(test_ids),
        test_mse_per_joint=tuple(float(v) for v in test_joints),
        parameters=model.parameter_count(),
    )
    return model, meta


def refit_linear(
    nominal: LinearInverse, trajs: list[TrajectoryData], prior_samples: float
) -> LinearInverse:
    """Least squares on new trajectories with the nominal fit as the prior (recursive least
    squares from the nominal coefficients): the nominal taps count as `prior_samples` samples
    of evidence, each feature scaled by its mean square in the new data, so a direction the
    new runs excite moves to their fit and one they do not stays nominal. 0: the new data's
    fit alone."""
    XtX, XtY = _normal_equations(nominal, trajs)
    n_rows = sum(len(t.q) for t in trajs)
    prior = prior_samples * np.maximum(np.diag(XtX) / n_rows, 1e-12)
    with torch.no_grad():
        w, b = nominal.fir.weight.double().numpy(), nominal.fir.bias.double().numpy()
    coef_nominal = np.concatenate([w.T, b[None, :]])
    lam = RIDGE * np.trace(XtX) / len(XtX)
    A = XtX + np.diag(prior) + lam * np.eye(len(XtX))
    coef = np.linalg.solve(A, XtY + prior[:, None] * coef_nominal)
    model = LinearInverse(nominal.config)
    with torch.no_grad():
        model.in_mean.copy_(nominal.in_mean)
        model.fir.weight.copy_(torch.as_tensor(coef[:-1].T))
        model.fir.bias.copy_(torch.as_tensor(coef[-1]))
    return model.eval()


def _normal_equations(
    model: LinearInverse, trajs: list[TrajectoryData]
) -> tuple[np.ndarray, np.ndarray]:
    """X^T X and X^T R over the trajectories' windows (the features and a constant, against
    the residual of the command around the centre sample), one trajectory at a time."""
    a, J = model.anchor_index(), model.config.joints
    n_feat = model.fir.in_features + 1
    XtX = np.zeros((n_feat, n_feat))
    XtY = np.zeros((n_feat, J))
    for tr in trajs:
        w, y = _windows(tr, model.config)
        with torch.no_grad():
            X = model.features(torch.from_numpy(np.ascontiguousarray(w))).numpy()
        X = np.concatenate([X, np.ones((len(X), 1))], axis=1)
        R = y - w[:, a, :J]  # the residual around the centre sample (what the FIR adds)
        XtX += X.T @ X
        XtY += X.T @ R
    return XtX, XtY


def _mse(model: LinearInverse, trajs: list[TrajectoryData]) -> tuple[float, float]:
    """(the model's MSE, "output = input"'s MSE), rad^2, over the trajectories' windows."""
    err, base = _joint_mse(model, trajs)
    return float(err.mean()), float(base.mean())


def _joint_mse(model: LinearInverse, trajs: list[TrajectoryData]) -> tuple[np.ndarray, np.ndarray]:
    """The same per joint, (J,) each: the model's (the fit check's promise) and the baseline's."""
    a, J = model.anchor_index(), model.config.joints
    err, base, count = np.zeros(J), np.zeros(J), 0
    for tr in trajs:
        w, y = _windows(tr, model.config)
        with torch.no_grad():
            pred = model(torch.from_numpy(np.ascontiguousarray(w))).numpy()
        err += ((pred - y) ** 2).sum(0)
        base += ((w[:, a, :J] - y) ** 2).sum(0)
        count += len(y)
    return err / count, base / count


def filter_taps(model: LinearInverse) -> dict:
    """The fitted FIR in the robot's generic form (shared/feedforward_mode.py LinearFilter,
    the FeedforwardFilter message), with x = q_d - in_mean:

        q_f(n) = bias + sum_t taps[:, t] @ x(n + t - a)
                      + sum_k memory_taps[:, k] @ (m_k(n - a) - in_mean)

    The model's features (deviations from the centre, centre - mean, slow-past averages at the
    window's first sample minus the centre) are folded back into plain taps:

        taps[:, t] = W_rel[:, t] (t != a)
        taps[:, a] = W_rel[:, a] + I - sum_t W_rel[:, t] + W_c - sum_k W_m[:, k]
        memory_taps = W_m,   bias = b + in_mean
    """
    cfg = model.config
    T, J = cfg.window, cfg.joints
    K = cfg.input_width // J - 1
    a = model.anchor_index()
    W = model.fir.weight.detach().double().numpy()
    W_rel, W_c = W[:, : T * J].reshape(J, T, J), W[:, T * J : T * J + J]
    W_m = W[:, T * J + J :].reshape(J, K, J)
    taps = W_rel.copy()
    taps[:, a, :] += np.eye(J) - W_rel.sum(axis=1) + W_c - W_m.sum(axis=1)
    mean = model.in_mean.detach().double().numpy()
    bias = model.fir.bias.detach().double().numpy() + mean
    spec = {"taps": taps, "bias": bias, "in_mean": mean.copy(), "anchor": a, "kind": "fir"}
    if K:
        spec |= {"memory_taps": W_m.copy(), "memory_s": np.asarray(cfg.memory_s, float),
                 "rate_hz": float(cfg.rate_hz)}  # fmt: skip
    return spec
