"""The two GRU models: shapes, normalisation, window helpers, checkpoints."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from services.inference.models import (
    CheckpointError,
    CheckpointMeta,
    ForwardGRU,
    InverseBiGRU,
    ModelConfig,
    Normalisation,
    build_model,
    centered_windows,
    forward_windows,
    load_checkpoint,
    predict_trajectory,
    save_checkpoint,
)
from shared.robot_description import load_arm

SMALL = {"hidden": 8, "window": 10}


def _meta(cfg: ModelConfig) -> CheckpointMeta:
    arm = load_arm()
    return CheckpointMeta(cfg, arm.joint_names, arm.fingerprint(), "ds123", 0.01, 0.02, 5)


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_shapes_and_raw_units(kind: str) -> None:
    cfg = dataclasses.replace(ModelConfig.default(kind), **SMALL)
    model = build_model(cfg).eval()
    D = cfg.input_width  # 7 joints + 3 x 7 slow-past channels
    assert D == 28
    w = torch.randn(4, cfg.window, D)
    assert model(w).shape == (4, 7)
    with pytest.raises(ValueError, match="expects a window"):
        model(torch.randn(4, cfg.window + 1, D))
    with pytest.raises(ValueError, match="expects a window"):
        model(torch.randn(4, cfg.window, D - 1))


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_untrained_model_predicts_anchor_plus_mean_residual(kind: str) -> None:
    # zero-initialised head: before training the output is the anchor sample (last command /
    # window centre) plus the mean residual, i.e. never worse than "output = input"
    cfg = dataclasses.replace(ModelConfig.default(kind), **SMALL)
    z, o = (0.0,) * 7, (1.0,) * 7
    M = cfg.input_width - 7
    model = build_model(cfg, Normalisation(z, o, o, (0.1,) * 7, o, (1.0,) * M)).eval()
    w = torch.randn(3, cfg.window, cfg.input_width)
    anchor = (w[:, -1] if kind == "forward" else w[:, cfg.window // 2])[:, :7]
    assert torch.allclose(model(w), anchor + 0.1, atol=1e-6)


def test_fit_normalisation_uses_data_statistics() -> None:
    cfg = dataclasses.replace(ModelConfig.default("inverse"), **SMALL)
    model = InverseBiGRU(cfg)
    torch.manual_seed(0)  # statistics of random data: fixed so the tolerances always hold
    w = torch.randn(200, cfg.window, cfg.input_width) * 3 + 2
    y = w[:, cfg.window // 2, :7] + 0.5
    model.fit_normalisation(w, y)
    n = model.normalisation()
    assert all(abs(m - 2) < 0.2 for m in n.in_mean)
    assert all(abs(s - 3) < 0.2 for s in n.in_std)
    assert all(abs(m - 0.5) < 1e-5 for m in n.out_mean)  # residual around the window centre
    T = cfg.window  # iid samples: x - anchor has variance 2 sigma^2, except the anchor itself
    assert all(abs(s - 3 * (2 * (T - 1) / T) ** 0.5) < 0.3 for s in n.rel_std)
    with pytest.raises(ValueError, match="targets must be"):
        model.fit_normalisation(w, y[:, :3])


def test_forward_windows_are_causal_and_padded_with_first_sample() -> None:
    u = torch.arange(6.0).reshape(6, 1).repeat(1, 2)
    w = forward_windows(u, 3)
    assert w.shape == (6, 3, 2)
    assert w[0, :, 0].tolist() == [0, 0, 0]  # before t=0 the robot rested at u[0]
    assert w[1, :, 0].tolist() == [0, 0, 1]
    assert w[4, :, 0].tolist() == [2, 3, 4]  # row t = u(t-2 .. t): response row t
    assert forward_windows(torch.randn(2, 6, 2), 3).shape == (2, 6, 3, 2)


def test_centered_windows_pad_both_ends() -> None:
    x = torch.arange(6.0).reshape(6, 1)
    w = centered_windows(x, 4)
    assert w.shape == (6, 4, 1)
    assert w[0, :, 0].tolist() == [0, 0, 0, 1]  # t-2 .. t+1
    assert w[3, :, 0].tolist() == [1, 2, 3, 4]
    assert w[5, :, 0].tolist() == [3, 4, 5, 5]


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_whole_trajectory_is_differentiable(kind: str) -> None:
    cfg = dataclasses.replace(ModelConfig.default(kind), **SMALL)
    model = build_model(cfg).eval()
    u = torch.randn(40, 7, requires_grad=True)
    y = predict_trajectory(model, u, chunk=16)
    assert y.shape == (40, 7)
    (g,) = torch.autograd.grad(y.pow(2).sum(), u, retain_graph=True)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    if kind == "forward":
        # causality: response row t depends on command rows up to t, never later ones
        (g_row,) = torch.autograd.grad(y[10].sum(), u, retain_graph=False)
        assert g_row[11:].abs().sum() == 0 and g_row[10].abs().sum() > 0


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_checkpoint_round_trip(tmp_path, kind: str) -> None:
    cfg = dataclasses.replace(ModelConfig.default(kind), **SMALL)
    model = build_model(cfg)
    w = torch.randn(50, cfg.window, cfg.input_width)
    model.fit_normalisation(w, torch.randn(50, 7))
    model.eval()
    path = save_checkpoint(tmp_path / "m.pt", model, _meta(cfg))
    assert not list(tmp_path.glob("*.tmp"))
    loaded, meta = load_checkpoint(path, expect_arm_fingerprint=load_arm().fingerprint())
    assert meta.config == cfg and meta.joint_names == load_arm().joint_names
    assert meta.normalisation == model.normalisation()
    assert meta.dataset_fingerprint == "ds123" and meta.test_mse == 0.02
    assert not loaded.training
    assert torch.allclose(loaded(w[:3]), model(w[:3]))


def test_checkpoint_refuses_other_robot_corruption_and_versions(tmp_path) -> None:
    cfg = dataclasses.replace(ModelConfig.default("forward"), **SMALL)
    path = save_checkpoint(tmp_path / "m.pt", build_model(cfg), _meta(cfg))
    with pytest.raises(CheckpointError, match="fingerprint"):
        load_checkpoint(path, expect_arm_fingerprint="0000000000000000")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(broken)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    payload = torch.load(path, weights_only=True)
    payload["version"] = 99
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(tmp_path / "v99.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a flextrack checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        ModelConfig(kind="sideways")
    with pytest.raises(ValueError, match="dropout"):
        ModelConfig(dropout=1.0)
    with pytest.raises(ValueError, match="kind='forward'"):
        ForwardGRU(ModelConfig.default("inverse"))
