"""The slow-past channels (services/inference/memory.py): one definition, three evaluations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.inference.memory import MemoryBank, with_memory, with_memory_torch

TAUS = (0.5, 1.5, 4.0)


def test_batch_stream_and_torch_agree_and_start_at_rest() -> None:
    x = np.random.default_rng(0).normal(size=(900, 7)).cumsum(0) * 0.01
    batch = with_memory(x, TAUS, 100.0)
    assert batch.shape == (900, 7 * 4) and np.array_equal(batch[:, :7], x)
    bank = MemoryBank(TAUS, 100.0, 7)
    stream = np.array([bank.push(row) for row in x])
    np.testing.assert_allclose(stream, batch, atol=1e-12)
    np.testing.assert_allclose(batch[0, 7:], np.tile(x[0], 3))  # at rest at the first sample
    t = torch.tensor(x, requires_grad=True)
    out = with_memory_torch(t, TAUS, 100.0)
    np.testing.assert_allclose(out.detach().numpy(), batch, atol=1e-12)
    (g,) = torch.autograd.grad(out[500, 7 + 14 + 3], t)  # 4 s average of joint 3 at t = 500
    assert g[501:].abs().max() < 1e-12 and g[:501, 3].sum() == pytest.approx(1.0)  # causal


def test_each_average_follows_a_step_with_its_time_constant() -> None:
    x = np.zeros((1000, 1))
    x[100:] = 1.0
    m = with_memory(x, TAUS, 100.0)
    for k, tau in enumerate(TAUS):
        after_tau = m[100 + round(tau * 100), 1 + k]
        assert after_tau == pytest.approx(1 - np.exp(-1), abs=0.01), tau
    assert np.array_equal(with_memory(x, (), 100.0), x)
    with pytest.raises(ValueError, match="time constants"):
        with_memory(x, (0.0,), 100.0)
