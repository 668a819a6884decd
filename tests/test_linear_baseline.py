"""The linear inverse baseline: least squares recovers a linear plant's inverse; it is served
through the same filter path as the BRNN and survives a checkpoint round trip."""

from __future__ import annotations

import numpy as np
import torch

from services.coordinator.science.trajectories import TrainingSetSpec, generate
from services.inference.feedforward import brnn_filter
from services.inference.linear import filter_taps, fit_linear
from services.inference.models import load_checkpoint, save_checkpoint
from services.inference.registry import ModelRegistry
from shared.feedforward_mode import FeedforwardPlayout, LinearFilter
from shared.messages import FeedforwardCommand, FeedforwardFilter
from tests.fakes.linear_plant import ARM, PARAMS, lagged, lagged_dataset


def test_linear_fit_inverts_a_linear_plant(tmp_path) -> None:
    _, meta = fit_linear(lagged_dataset(tmp_path / "lin"), window=20)
    K = len(meta.config.memory_s)  # the slow-past channels the BRNN reads too
    assert K == 3 and meta.parameters == 7 * (20 * 7 + 7 + K * 7) + 7
    # held-out trajectories: nearly exact, far better than "output = input"
    assert meta.test_mse < 1e-3 * meta.baseline_test_mse, (meta.test_mse, meta.baseline_test_mse)
    _, nonlin = fit_linear(lagged_dataset(tmp_path / "nl", nonlinear=0.05), window=20)
    assert nonlin.test_mse > 10 * meta.test_mse  # what it cannot do is visible in the MSE


def test_linear_checkpoint_is_served_like_the_brnn(tmp_path) -> None:
    ds = lagged_dataset(tmp_path / "lin")
    model, meta = fit_linear(ds, window=20)
    path = save_checkpoint(tmp_path / "models" / "linear.pt", model, meta)
    loaded, meta2 = load_checkpoint(path, expect_arm_fingerprint=ARM.fingerprint())
    assert meta2.config == meta.config
    q_d = generate(next(iter(TrainingSetSpec(1, 0, seed=99, params=PARAMS).items())), ARM, PARAMS)
    a, b = brnn_filter(model, q_d), brnn_filter(loaded, q_d)
    assert np.array_equal(a, b)
    registry = ModelRegistry(ARM.fingerprint(), ARM.dof)
    report = registry.load(tmp_path / "models")
    assert "linear" in report.models and not report.errors
    served = registry.get("linear").model
    assert next(served.parameters()).dtype == torch.float64  # taps kept in double
    np.testing.assert_allclose(brnn_filter(served, q_d), a, atol=1e-12)
    # the filter output inverts the plant: played through it, it reproduces q_d
    q = lagged(a, np.linspace(-0.01, 0.01, ARM.dof))
    assert np.abs(q - q_d)[40:-40].max() < 0.2 * np.abs(lagged(q_d, 0 * q_d[0]) - q_d).max()


def test_memory_lets_the_linear_filter_see_a_slow_loop(tmp_path) -> None:
    """A plant whose response carries 2 s of its command's past: the 0.2 s window alone
    cannot invert it; the same window with the slow-past channels can."""
    ds = lagged_dataset(tmp_path / "slow", slow=0.3)
    _, plain = fit_linear(ds, window=20, memory_s=())
    _, memory = fit_linear(ds, window=20)
    assert plain.config.memory_s == () and memory.config.memory_s == (0.5, 1.5, 4.0)
    assert memory.test_mse < 0.3 * plain.test_mse, (memory.test_mse, plain.test_mse)


def test_exported_taps_are_the_same_filter_at_the_robot(tmp_path) -> None:
    """filter_taps folds the fitted FIR (with and without its slow-past channels) into the
    robot's generic LinearFilter: a robot that streams the q_d and lacks every learned q_f
    plays, tick by tick from what it holds, the same q_f as the batch filter."""
    ds = lagged_dataset(tmp_path / "lin", nonlinear=0.05)
    q_d = generate(next(iter(TrainingSetSpec(1, 0, seed=5, params=PARAMS).items())), ARM, PARAMS)
    for memory in ((), None):  # None: the default slow-past channels
        model, _ = fit_linear(ds, window=20, memory_s=memory)
        spec = filter_taps(model)
        linear = LinearFilter.from_message(FeedforwardFilter(seq=1, stamp=0.0, **spec), ARM.dof)
        assert linear is not None and linear.window == 20 and linear.anchor == 10
        assert (linear.decay is None) == (memory == ())
        reference = brnn_filter(model, q_d)
        playout = FeedforwardPlayout(ARM.dof)
        playout.set_filter(linear)
        delay = 12  # the robot holds q_d up to n + 12 >= n + 9, the filter's future
        at_robot = []
        for k in range(len(q_d) + delay):
            if k < len(q_d):
                playout.submit(FeedforwardCommand(k, 0.0, k, q_d[k], None, 0.0, delay))
            tick = playout.next_command(q_d[0], k / 100.0)
            if tick.index >= 0:
                at_robot.append(tick.target)  # k = 0: q_c = q_f
        assert playout.stats.levels() == {"learned": 0, "linear": len(q_d), "none": 0}
        np.testing.assert_allclose(np.array(at_robot), reference, atol=1e-9)
        assert np.abs(reference - q_d).max() > 1e-3  # the filter does something to compare
