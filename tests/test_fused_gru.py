"""The fused GRU (services/inference/fused_gru.py) against torch's nn.GRU: outputs, gradients."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from services.inference.fused_gru import (
    GruStackFn,
    _mask,
    _params,
    _project,
    dropout,
    gru_sequence,
)
from services.inference.models import ModelConfig, build_model


def _grads(out: torch.Tensor, w: torch.Tensor, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad((out * w).sum(), inputs))


@pytest.mark.parametrize(("layers", "bidirectional"), [(3, False), (2, True), (1, False)])
def test_matches_nn_gru_outputs_and_every_gradient(layers: int, bidirectional: bool) -> None:
    torch.manual_seed(0)
    gru = nn.GRU(5, 6, num_layers=layers, batch_first=True, bidirectional=bidirectional)
    gru = gru.double()
    x = torch.randn(4, 9, 5, dtype=torch.double, requires_grad=True)
    ref, _ = gru(x)
    out = gru_sequence(gru, x)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-12)
    w = torch.randn_like(ref)  # a generic upstream gradient: every output step is used
    inputs = [x, *gru.parameters()]
    for got, want in zip(_grads(out, w, inputs), _grads(ref, w, inputs), strict=True):
        assert torch.allclose(got, want, atol=1e-11)


def test_gradcheck_against_finite_differences() -> None:
    torch.manual_seed(1)
    gru = nn.GRU(3, 4, num_layers=2, batch_first=True, bidirectional=True).double()
    x = torch.randn(2, 5, 3, dtype=torch.double, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: gru_sequence(gru, v), (x,))


def test_eval_mode_ignores_dropout_and_train_mode_applies_it() -> None:
    torch.manual_seed(2)
    gru = nn.GRU(3, 8, num_layers=3, batch_first=True, dropout=0.5).double()
    x = torch.randn(16, 6, 3, dtype=torch.double)
    gru.eval()
    assert torch.allclose(gru_sequence(gru, x), gru(x)[0], atol=1e-12)
    gru.train()
    torch.manual_seed(3)
    a = gru_sequence(gru, x)
    torch.manual_seed(3)
    assert torch.equal(a, gru_sequence(gru, x))  # seeded: reproducible
    assert not torch.allclose(a, gru_sequence(gru, x))  # and random


def test_dropout_keeps_one_minus_p_and_rescales() -> None:
    torch.manual_seed(4)
    x = torch.ones(200_000)
    y = dropout(x, 0.3)
    kept = y != 0
    assert abs(float(kept.float().mean()) - 0.7) < 0.005
    assert torch.allclose(y[kept], torch.full_like(y[kept], 1 / 0.7))


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_models_fused_path_matches_reference_path(kind: str) -> None:
    # the models use the fused GRU by default; `fused = False` is torch's own nn.GRU
    cfg = dataclasses.replace(ModelConfig.default(kind), window=12)
    torch.manual_seed(5)
    model = build_model(cfg).eval()
    with torch.no_grad():  # a non-zero head, so the output depends on the GRU
        model.head.weight.normal_(0.0, 0.3)
    w = torch.randn(6, cfg.window, cfg.input_width, requires_grad=True)
    params = [w, *model.parameters()]
    y = model(w)
    g = _grads(y, torch.ones_like(y), params)
    model.fused = False
    y_ref = model(w)
    g_ref = _grads(y_ref, torch.ones_like(y_ref), params)
    assert torch.allclose(y, y_ref, atol=1e-6)
    for got, want in zip(g, g_ref, strict=True):
        assert torch.allclose(got, want, atol=1e-5, rtol=1e-4)


def test_dropout_masks_act_on_the_inputs_of_the_upper_layers() -> None:
    # the wavefront kernel with explicit masks against nn.GRU layers chained by hand, each
    # upper layer's input multiplied by its mask (mask of layer l at time t: wave t + l)
    torch.manual_seed(6)
    L, H, T, B = 3, 5, 7, 4
    gru = nn.GRU(3, H, num_layers=L, batch_first=True).double()
    x = torch.randn(B, T, 3, dtype=torch.double, requires_grad=True)
    masks = (torch.rand(T + L - 1, L - 1, H, B, dtype=torch.double) > 0.4).double() / 0.6
    layers = [_params(gru, f"l{k}") for k in range(L)]
    gi0 = _project(x.permute(2, 1, 0), layers[0][0], layers[0][2])[None]
    out = GruStackFn.apply(
        gi0,
        torch.stack([lay[1] for lay in layers]),
        torch.stack([lay[3] for lay in layers]),
        torch.stack([lay[0] for lay in layers[1:]]),
        torch.stack([lay[2] for lay in layers[1:]]),
        masks,
        True,
    ).permute(2, 0, 1)  # (B, T, H)
    y = x
    for k in range(L):
        single = nn.GRU(y.shape[-1], H, batch_first=True).double()
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(single, f"{name}_l0").data = getattr(gru, f"{name}_l{k}").data
        if k > 0:  # masks[t + k, k - 1] is (H, B)
            m = torch.stack([masks[t + k, k - 1] for t in range(T)]).permute(2, 0, 1)
            y = y * m
        y = single(y)[0]
    assert torch.allclose(out, y, atol=1e-12)
    w = torch.randn_like(y)
    (g,) = torch.autograd.grad((out * w).sum(), x)
    (g_ref,) = torch.autograd.grad((y * w).sum(), x)
    assert torch.allclose(g, g_ref, atol=1e-11)
    assert torch.autograd.gradcheck(
        lambda v: GruStackFn.apply(
            _project(v.permute(2, 1, 0), layers[0][0], layers[0][2])[None],
            torch.stack([lay[1] for lay in layers]),
            torch.stack([lay[3] for lay in layers]),
            torch.stack([lay[0] for lay in layers[1:]]),
            torch.stack([lay[2] for lay in layers[1:]]),
            masks[: 4 + L - 1, :, :, :2].contiguous(),
            True,
        ),
        (x[:2, :4].detach().requires_grad_(),),
    )


def test_half_dropout_mask_from_random_bits_is_bernoulli_half_like_rand_like() -> None:
    # p = 0.5 takes the bit path of `_mask`, any other p the `rand_like` reference: both must
    # keep half of the elements scaled by 2, with no correlation between neighbouring elements
    # (bits of one draw sit next to each other) or along the batch
    torch.manual_seed(7)
    like = torch.empty(53, 3, 16, 256)
    fast = _mask(like, 0.5)
    torch.manual_seed(7)
    ref = torch.rand_like(like).ge_(0.5).to(like.dtype).mul_(2.0)
    assert fast.shape == like.shape and fast.dtype == like.dtype
    assert set(fast.unique().tolist()) == {0.0, 2.0}
    for m in (fast, ref):
        kept = (m > 0).double().flatten()
        assert abs(float(kept.mean()) - 0.5) < 0.003  # 651k draws: 4 sigma
        c = kept - kept.mean()
        for lag in (1, 15, 16, 17, 256):
            corr = float((c[:-lag] * c[lag:]).mean() / c.var())
            assert abs(corr) < 0.006, (lag, corr)
    torch.manual_seed(7)
    assert torch.equal(fast, _mask(like, 0.5))  # seeded: reproducible
    assert not torch.equal(fast, _mask(like, 0.5))
    odd = torch.empty(5, 3)  # not a multiple of 16 elements: the rand_like path
    assert set(_mask(odd, 0.5).unique().tolist()) <= {0.0, 2.0}


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_no_grad_forward_skips_the_saved_activations_and_gives_the_same_output(kind: str) -> None:
    cfg = dataclasses.replace(ModelConfig.default(kind), window=9)
    torch.manual_seed(8)
    model = build_model(cfg).eval()
    with torch.no_grad():
        model.head.weight.normal_(0.0, 0.3)
    w = torch.randn(5, cfg.window, cfg.input_width)
    with_graph = model(w)
    assert with_graph.grad_fn is not None
    with torch.no_grad():
        plain = model(w)
    assert plain.grad_fn is None
    assert torch.equal(plain, with_graph.detach())
