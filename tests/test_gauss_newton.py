"""Gauss-Newton ILC steps: the interpolated window Jacobian against the exact derivatives of
the model, the solver against a dense least-squares solution, the ILC against the exact-adjoint
reference."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from fakes.inference import FirForwardModel, random_model
from fakes.inference import smooth_trajectory as traj

from services.inference.gauss_newton import WindowJacobian, solve
from services.inference.ilc import (
    IlcConfig,
    error_weights,
    memory_of,
    model_gradient,
    predict,
    rest_windows,
    run_ilc,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def _jacobian(model, u: np.ndarray, stride: int) -> WindowJacobian:
    u_t = torch.as_tensor(u, dtype=next(model.parameters()).dtype)
    with torch.no_grad():
        windows = rest_windows(u_t, u_t[0], model.config.window, memory_of(model))
    return WindowJacobian.at(model, windows, stride)


# slow-past channels of 0.05 and 0.2 s (5 and 20 samples at 100 Hz): longer than the window
@pytest.mark.parametrize("memory_s", [(), (0.05, 0.2)])
def test_exact_jacobian_products_match_finite_differences_and_the_adjoint(memory_s):
    model = random_model("forward", window=8, hidden=6, seed=1, memory_s=memory_s)
    model = copy.deepcopy(model).double()
    rng = np.random.default_rng(1)
    u = traj(rng, 45)
    jac = _jacobian(model, u, stride=1)  # a knot at every row: no interpolation
    for _ in range(2):
        v = rng.normal(size=u.shape)
        eps = 1e-6
        fd = predict(model, u + eps * v, rest=u[0]) - predict(model, u - eps * v, rest=u[0])
        np.testing.assert_allclose(jac.matvec(torch.as_tensor(v)).numpy(), fd / (2 * eps),
                                   rtol=1e-5, atol=1e-8)  # fmt: skip
        r = rng.normal(size=u.shape)  # J^T r is the exact adjoint (autograd VJP)
        np.testing.assert_allclose(jac.rmatvec(torch.as_tensor(r)).numpy(),
                                   model_gradient(model, u, r), rtol=1e-6, atol=1e-9)  # fmt: skip


@pytest.mark.parametrize("N", [2, 5, 30, 61])  # knots at both rows, one segment, padded
def test_interpolated_jacobian_is_close_and_its_transpose_exact(N):
    model = copy.deepcopy(random_model("forward", window=8, hidden=6, seed=2)).double()
    rng = np.random.default_rng(2)
    u = traj(rng, N, amp=0.2)
    exact, coarse = _jacobian(model, u, 1), _jacobian(model, u, 5)
    v = torch.as_tensor(traj(rng, N))
    r = torch.as_tensor(rng.normal(size=u.shape))
    # adjoint identity <J v, r> = <v, J^T r> holds exactly for the interpolated J too
    assert float((coarse.matvec(v) * r).sum()) == pytest.approx(
        float((v * coarse.rmatvec(r)).sum()), rel=1e-10
    )
    ref = exact.matvec(v)
    rel = float((coarse.matvec(v) - ref).norm() / ref.norm())
    assert rel < 2e-2, rel  # a smooth trajectory: the pose changes little between knots
    if N == 2:
        assert rel < 1e-12  # a knot at both rows: exact


@pytest.mark.parametrize("memory_s", [(), (0.1,)])
def test_solve_matches_the_dense_damped_least_squares_solution(memory_s):
    model = random_model("forward", window=6, hidden=5, seed=3, memory_s=memory_s)
    model = copy.deepcopy(model).double()
    rng = np.random.default_rng(3)
    N, J = 20, 7
    u = traj(rng, N)
    jac = _jacobian(model, u, 4)
    eye = torch.eye(N * J, dtype=torch.float64)
    dense = torch.stack([jac.matvec(eye[i].view(N, J)).reshape(-1) for i in range(N * J)], 1)
    e = torch.as_tensor(rng.normal(size=(N, J)))
    w = torch.as_tensor(error_weights(N, 6, 0.5))[:, None]
    mu = 1e-2
    Wd = w.expand(N, J).reshape(-1)
    A = dense.T @ (Wd[:, None] * dense) + mu**2 * torch.eye(N * J, dtype=torch.float64)
    expected = torch.linalg.solve(A, dense.T @ (Wd * e.reshape(-1))).view(N, J)
    got = solve(jac, e, w, mu, iterations=N * J, rtol=1e-12)
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=1e-6, atol=1e-8)


def test_gauss_newton_ilc_reaches_the_exact_reference_with_few_model_passes():
    """The FIR flexible joint (a lag with coupling and a nonlinearity): steepest descent needs
    tens of passes for the weakly passed components, Gauss-Newton a few."""
    model = FirForwardModel(T=20, nonlinearity=0.2)
    q_d = traj(np.random.default_rng(4), 200)
    ref = run_ilc(model, q_d, config=IlcConfig(adjoint="exact", max_iterations=50,
                                               tolerance=1e-4, floor=0.0))  # fmt: skip
    fast = run_ilc(model, q_d, config=IlcConfig(jacobian_stride=5, floor=0.0))
    assert fast.converged and np.all(np.diff(fast.error_history) < 0), fast.reason
    assert fast.error_history[-1] < 1.05 * ref.error_history[-1]
    assert fast.gradient_passes == 0 and fast.jacobians >= 1
    assert fast.forward_passes + 2 * fast.jacobians < ref.gradient_passes / 3
    y = predict(model, fast.u, rest=q_d[0])  # the reported error is the model's
    assert np.linalg.norm(y - q_d) == pytest.approx(fast.error_history[-1], rel=1e-3)


def test_gauss_newton_ilc_with_slow_past_channels_matches_the_exact_adjoint():
    """A forward GRU with slow-past channels: the Gauss-Newton steps (Jacobian through the
    averages) reach at least what 40 exact-adjoint iterations reach, in far fewer passes."""
    model = copy.deepcopy(random_model("forward", window=8, hidden=6, seed=5, memory_s=(0.1, 0.4)))
    model = model.double()
    q_d = traj(np.random.default_rng(5), 150, amp=0.2)
    ref = run_ilc(model, q_d, config=IlcConfig(adjoint="exact", max_iterations=40,
                                               tolerance=1e-5, floor=0.0))  # fmt: skip
    fast = run_ilc(model, q_d, config=IlcConfig(jacobian_stride=5, floor=0.0))
    assert np.all(np.diff(fast.error_history) < 0), fast.reason
    assert fast.error_history[-1] < 1.05 * ref.error_history[-1] + 1e-9, (fast.reason, ref.reason)
    assert fast.error_history[-1] < 1e-3 * fast.error_history[0]
    y = predict(model, fast.u, rest=q_d[0])
    assert np.linalg.norm(y - q_d) == pytest.approx(fast.error_history[-1], rel=1e-3)
