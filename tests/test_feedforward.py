"""BRNN filter: whole trajectory and the streaming state machine (start, gaps, end, reset)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fakes.inference import random_model
from fakes.inference import smooth_trajectory as traj

from services.inference.fast_bigru import FastBiGRUWindow
from services.inference.feedforward import StreamingFilter, brnn_filter

ATOL = 2e-5  # float32 model: batch-1 and batched GRU kernels round differently


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def model():
    return random_model("inverse", window=10, hidden=8, layers=2, seed=1)


def stream(f: StreamingFilter, q: np.ndarray, first: int = 0, end: bool = True) -> dict:
    out = {}
    for i, x in enumerate(q):
        for idx, y in f.push(first + i, x, end=end and i == len(q) - 1):
            assert idx not in out
            out[idx] = y
    return out


def as_array(out: dict, indices) -> np.ndarray:
    return np.array([out[i] for i in indices])


def test_batch_filter_shape_edges_and_validation(model):
    q = traj(np.random.default_rng(0), 80)
    qf = brnn_filter(model, q)
    assert qf.shape == q.shape
    # Edge padding = at rest: a constant prefix gives the same output as a longer one.
    longer = np.vstack([np.tile(q[0], (30, 1)), q])
    np.testing.assert_allclose(brnn_filter(model, longer)[30:], qf, atol=ATOL)
    with pytest.raises(ValueError, match="J=7"):
        brnn_filter(model, q[:, :5])
    with pytest.raises(ValueError, match="inverse model"):
        brnn_filter(random_model("forward"), q)


def test_streaming_equals_batch_and_emits_after_lookahead(model):
    q = traj(np.random.default_rng(1), 60)
    f = StreamingFilter(model)
    L = f.lookahead
    assert L == 10 - 1 - 5
    emitted_at = {}
    out = {}
    for t, x in enumerate(q):
        for idx, y in f.push(t, x, end=t == len(q) - 1):
            emitted_at[idx] = t
            out[idx] = y
    assert sorted(out) == list(range(60))
    assert all(emitted_at[i] == i + L for i in range(60 - L))  # as soon as L future samples
    np.testing.assert_allclose(as_array(out, range(60)), brnn_filter(model, q), atol=ATOL)
    assert not f.active and f.stats.emitted == 60


def test_short_stream_and_finish(model):
    q = traj(np.random.default_rng(2), 3)
    f = StreamingFilter(model)
    assert [f.push(i, x) for i, x in enumerate(q)] == [[], [], []]
    out = dict(f.finish())
    np.testing.assert_allclose(as_array(out, range(3)), brnn_filter(model, q), atol=ATOL)
    # after the end, the next sample starts a new stream, edge-padded again
    q2 = traj(np.random.default_rng(3), 20)
    out2 = stream(f, q2, first=100)
    np.testing.assert_allclose(as_array(out2, range(100, 120)), brnn_filter(model, q2), atol=ATOL)


def test_small_gap_is_filled_by_interpolation(model):
    q = traj(np.random.default_rng(4), 50)
    f = StreamingFilter(model)
    keep = [i for i in range(50) if i not in (20, 21, 22)]
    out = {}
    for n, i in enumerate(keep):
        out.update(dict(f.push(i, q[i], end=n == len(keep) - 1)))
    filled = q.copy()
    for k, i in enumerate((20, 21, 22), start=1):
        filled[i] = q[19] + (q[23] - q[19]) * k / 4
    assert sorted(out) == list(range(50)) and f.stats.filled == 3
    np.testing.assert_allclose(as_array(out, range(50)), brnn_filter(model, filled), atol=ATOL)


def test_long_gap_restarts_the_stream(model):
    q = traj(np.random.default_rng(5), 60)
    f = StreamingFilter(model, max_gap=4)
    out = stream(f, q[:25], end=False)
    out.update(stream(f, q[35:], first=35))  # 10 samples missing > max_gap
    assert sorted(out) == list(range(25)) + list(range(35, 60)) and f.stats.restarts == 1
    np.testing.assert_allclose(as_array(out, range(25)), brnn_filter(model, q[:25]), atol=ATOL)
    np.testing.assert_allclose(as_array(out, range(35, 60)), brnn_filter(model, q[35:]), atol=ATOL)


def test_reset_duplicates_and_bad_samples(model):
    q = traj(np.random.default_rng(6), 40)
    f = StreamingFilter(model)
    stream(f, q[:15], end=False)
    assert f.push(14, q[14]) == [] and f.push(3, q[3]) == [] and f.stats.dropped == 2
    f.reset()
    assert not f.active
    out = stream(f, q[15:], first=0)  # a new stream may reuse seq numbers after reset
    np.testing.assert_allclose(as_array(out, range(25)), brnn_filter(model, q[15:]), atol=ATOL)
    with pytest.raises(ValueError, match="7 finite"):
        f.push(50, np.full(7, np.nan))
    with pytest.raises(ValueError, match="7 finite"):
        f.push(50, np.zeros(6))


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_fast_compiled_path_reproduces_the_torch_model(layers):
    m = random_model("inverse", window=12, hidden=6, layers=layers, seed=layers)
    fast = FastBiGRUWindow.build(m)
    assert fast is not None
    q = traj(np.random.default_rng(7), 40)
    f_fast, f_torch = StreamingFilter(m), StreamingFilter(m, fast=False)
    assert f_fast.uses_fast_path and not f_torch.uses_fast_path
    a, b = stream(f_fast, q), stream(f_torch, q)
    np.testing.assert_allclose(as_array(a, range(40)), as_array(b, range(40)), atol=ATOL)
    np.testing.assert_allclose(as_array(a, range(40)), brnn_filter(m, q), atol=ATOL)


def test_fast_path_refuses_a_model_it_does_not_reproduce():
    m = random_model("inverse", window=8, hidden=4, layers=1)
    m.forward = lambda w: torch.zeros(w.shape[0], 7) + 1.0  # not what the compiled path computes
    assert FastBiGRUWindow.build(m) is None
    assert FastBiGRUWindow.build(random_model("forward", window=8)) is None  # not bidirectional


def test_streaming_benchmark_helpers(model):
    from services.inference.bench import bench_filter, bench_stream_inprocess

    q = traj(np.random.default_rng(8), 120)
    out = bench_stream_inprocess(model, q, warmup=10)
    assert out["fast_path"] and out["samples"] == 110 and 0 < out["p50_ms"] <= out["p99_ms"]
    assert bench_filter(model, q, repeats=2)["samples"] == 120
