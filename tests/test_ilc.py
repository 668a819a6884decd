"""ILC on the learned forward model: exact adjoint, LTI adjoint, line search, convergence."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from fakes.inference import FirForwardModel, fir_plant, fir_response, random_model
from fakes.inference import smooth_trajectory as traj

from services.inference import ilc
from services.inference.ilc import (
    TIME_BUDGET,
    IlcConfig,
    error_weights,
    model_gradient,
    predict,
    run_ilc,
)
from services.inference.lti import identify_impulse_response, lti_adjoint, lti_response

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_model_gradient_matches_finite_differences():
    model = copy.deepcopy(random_model("forward", window=8, hidden=6)).double()
    rng = np.random.default_rng(1)
    u = traj(rng, 40)
    err = rng.normal(size=u.shape)
    g = model_gradient(model, u, err)
    for _ in range(3):
        v = rng.normal(size=u.shape)
        eps = 1e-6
        fd = (
            np.sum(predict(model, u + eps * v, rest=u[0]) * err)
            - np.sum(predict(model, u - eps * v, rest=u[0]) * err)
        ) / (2 * eps)
        assert np.sum(g * v) == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_impulse_response_and_lti_adjoint_exact_for_linear_model():
    model = FirForwardModel(T=12, nonlinearity=0.0).double()
    rng = np.random.default_rng(2)
    u = traj(rng, 60)
    h = identify_impulse_response(model, u[0])
    np.testing.assert_allclose(h[:12], fir_response(12), atol=1e-8)
    np.testing.assert_allclose(h[12], 0.0, atol=1e-8)  # memory is the window, nothing beyond
    e = rng.normal(size=u.shape)
    np.testing.assert_allclose(lti_adjoint(h, e), model_gradient(model, u, e), atol=1e-8)


@pytest.mark.parametrize("adjoint", ["gauss-newton", "exact", "lti"])
def test_ilc_converges_on_known_model(adjoint):
    model = FirForwardModel(T=20, nonlinearity=0.2)
    q_d = traj(np.random.default_rng(3), 400)
    seen = []
    cfg = IlcConfig(max_iterations=40, adjoint=adjoint, floor=1e-4)  # converge deep
    res = run_ilc(model, q_d, config=cfg, progress=lambda k, e: seen.append((k, e)))
    hist = np.array(res.error_history)
    assert res.converged, res.reason
    assert np.all(np.diff(hist) < 0)  # strictly decreasing: only descent steps are taken
    assert hist[-1] < 1e-3 * hist[0]
    assert [k for k, _ in seen] == list(range(res.iterations + 1))
    assert res.u.shape == q_d.shape and res.iterations == len(res.step_history)
    if adjoint == "exact":  # one forward+backward pass per iteration when steps are accepted
        assert res.forward_passes == 0 and res.gradient_passes >= res.iterations + 1
    elif adjoint == "gauss-newton":  # one forward pass per iteration, one Jacobian
        assert res.gradient_passes == 0 and res.forward_passes >= res.iterations + 1
        assert res.jacobians >= 1 and res.iterations <= 10
    else:
        assert res.gradient_passes == 0 and res.forward_passes >= res.iterations + 1
    # The model is the plant here: the refined input really tracks, q_f = q_d does not.
    true_err = np.linalg.norm(fir_plant(model, res.u, q_d[0]) - q_d)
    assert true_err < 1e-3 * np.linalg.norm(fir_plant(model, q_d, q_d[0]) - q_d)


def test_ilc_on_gru_decreases_monotonically_and_stops():
    model = random_model("forward", window=10, hidden=8, layers=2, seed=4)
    q_d = traj(np.random.default_rng(4), 120)
    res = run_ilc(model, q_d, config=IlcConfig(max_iterations=30, tolerance=1e-3, floor=1e-4))
    hist = np.array(res.error_history)
    assert np.all(np.diff(hist) < 0)
    assert res.converged and res.iterations < 30, res.reason
    assert hist[-1] < 0.1 * hist[0]
    y = predict(model, res.u, rest=q_d[0])
    assert np.linalg.norm(y - q_d) == pytest.approx(hist[-1], rel=1e-3, abs=1e-5)


def test_iteration_cap_and_zero_iterations():
    model = FirForwardModel(T=10)
    q_d = traj(np.random.default_rng(5), 100)
    res = run_ilc(model, q_d, config=IlcConfig(max_iterations=0))
    assert res.iterations == 0 and len(res.error_history) == 1
    np.testing.assert_allclose(res.u, q_d, atol=1e-6)  # float32 model precision
    res = run_ilc(model, q_d, config=IlcConfig(max_iterations=1, tolerance=0.0))
    assert res.iterations == 1 and res.reason == "iteration cap" and not res.converged


class _SlowModel(FirForwardModel):
    """A forward pass that takes 0.1 s of a fake clock, like a big model on a loaded host."""

    clock = 0.0

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        _SlowModel.clock += 0.1
        return super().forward(window)


def test_time_budget_is_never_overrun_and_keeps_the_best_u(monkeypatch):
    q_d = traj(np.random.default_rng(5), 100)
    cfg = IlcConfig(max_iterations=50, tolerance=0.0, floor=0.0, time_budget_s=1e-9)
    res = run_ilc(FirForwardModel(T=10), q_d, config=cfg)
    assert res.iterations == 0 and res.reason.startswith(TIME_BUDGET) and not res.converged
    np.testing.assert_allclose(res.u, q_d, atol=1e-6)  # nothing done: the initial u
    # N = 100 is one chunk: a pass (and an accepted iteration) takes 0.1 s. Passes end at
    # 0.1, 0.2, 0.3, 0.4 s; the next would end at 0.5 > 0.45, so the loop stops at 0.4 s
    # (checking only after an iteration, it would overrun to 0.5 s)
    monkeypatch.setattr(ilc.time, "perf_counter", lambda: _SlowModel.clock)
    cfg = IlcConfig(max_iterations=50, tolerance=0.0, floor=0.0, time_budget_s=0.45,
                    adjoint="exact")  # fmt: skip
    res = run_ilc(_SlowModel(T=10), q_d, config=cfg)
    assert res.reason.startswith(TIME_BUDGET) and res.seconds == pytest.approx(0.4)
    assert res.iterations == 3 and res.error_history[-1] < res.error_history[0]
    with pytest.raises(ValueError, match="time_budget_s"):
        IlcConfig(time_budget_s=0.0)


def test_start_weight_masks_padded_rows():
    np.testing.assert_array_equal(error_weights(6, 3, 0.0), [0, 0, 0, 1, 1, 1])
    model = FirForwardModel(T=10)
    q_d = traj(np.random.default_rng(6), 100)
    err = np.ones_like(q_d)
    g0 = model_gradient(model, q_d, err, weights=error_weights(100, 10, 0.0))
    g1 = model_gradient(model, q_d, err * error_weights(100, 10, 0.0)[:, None])
    np.testing.assert_allclose(g0, g1, atol=1e-6)


def test_bad_inputs_are_refused_with_clear_messages():
    model = FirForwardModel(T=10)
    q_d = traj(np.random.default_rng(7), 50)
    with pytest.raises(ValueError, match="N >= T=10"):
        run_ilc(model, q_d[:5])
    with pytest.raises(ValueError, match=r"\(N, J=7\)"):
        run_ilc(model, q_d[:, :6])
    bad = q_d.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        run_ilc(model, bad)
    with pytest.raises(ValueError, match="forward model"):
        run_ilc(random_model("inverse"), q_d)
    with pytest.raises(ValueError, match="adjoint"):
        IlcConfig(adjoint="magic")
    torch.manual_seed(0)


def test_lti_response_is_the_linear_models_output_change():
    model = FirForwardModel(T=12, nonlinearity=0.0).double()
    rng = np.random.default_rng(8)
    u = traj(rng, 60)
    du = 1e-3 * rng.normal(size=u.shape)
    h = identify_impulse_response(model, u[0])
    expected = predict(model, u + du, rest=u[0]) - predict(model, u, rest=u[0])
    np.testing.assert_allclose(lti_response(h, du), expected, atol=1e-10)


def test_ilc_benchmark_helper_reports_convergence():
    from services.inference.bench import bench_ilc, demo_trajectory

    q_d = demo_trajectory(300)
    assert q_d.shape == (300, 7)
    np.testing.assert_allclose(q_d[0], q_d[-1], atol=1e-9)  # at rest at home at both ends
    out = bench_ilc(FirForwardModel(T=10), q_d, IlcConfig(max_iterations=20))
    assert out["converged"] and out["iterations"] == len(out["error_history"]) - 1
    assert out["error"] == out["error_history"][-1] and out["cpu_seconds"] > 0
    assert out["forward_passes"] + out["gradient_passes"] >= out["iterations"]
    assert out["jacobians"] == 1 and out["seconds_per_pass"] > 0


def test_ilc_with_a_small_trained_gru_improves_the_true_plant():
    """Train the real ForwardGRU class on data from a known plant, run ILC on the model only,
    then play the refined input on the plant: the tracking error must drop a lot."""
    from services.inference.models import ModelConfig, build_model, forward_windows

    torch.manual_seed(0)
    T = 10
    plant = FirForwardModel(T=T, nonlinearity=0.2)
    rng = np.random.default_rng(0)
    us = [traj(rng, 200) for _ in range(12)]
    X = torch.cat([forward_windows(torch.tensor(u, dtype=torch.float32), T) for u in us])
    Y = torch.cat([torch.tensor(fir_plant(plant, u, u[0]), dtype=torch.float32) for u in us])
    model = build_model(ModelConfig("forward", 7, T, hidden=16, layers=1, dropout=0.0))
    model.fit_normalisation(X, Y)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(200):
        idx = torch.randint(0, len(X), (256,))
        loss = torch.mean((model(X[idx]) - Y[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    q_d = traj(np.random.default_rng(42), 300)
    res = run_ilc(model, q_d, config=IlcConfig(max_iterations=30, tolerance=1e-3, floor=1e-4))
    hist = np.array(res.error_history)
    assert res.converged and np.all(np.diff(hist) < 0), res.reason
    open_loop = np.linalg.norm(fir_plant(plant, q_d, q_d[0]) - q_d)
    assert np.linalg.norm(fir_plant(plant, res.u, q_d[0]) - q_d) < 0.1 * open_loop
