"""shared/motion.py: a reset path never steps faster than its speed, and ends at the goal."""

from __future__ import annotations

import numpy as np
import pytest

from shared.motion import max_step, slow_path
from shared.robot_description import load_arm

ARM = load_arm()


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_no_step_exceeds_the_speed_times_one_tick(fraction: float) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = (rng.uniform(ARM.lower, ARM.upper) for _ in range(2))
        speed = fraction * ARM.velocity_limit
        rows = slow_path(a, b, speed, 100.0)
        assert np.all(max_step(rows, a) <= speed / 100.0 + 1e-12)
        np.testing.assert_allclose(rows[-1], b, atol=1e-12)
        # not slower than it must be: the slowest joint's peak is (nearly) its speed
        assert np.max(max_step(rows, a) / (speed / 100.0)) > 0.95


def test_edge_cases() -> None:
    q = ARM.home
    rows = slow_path(q, q, 0.3, 100.0)  # already there: one row, the goal
    assert rows.shape == (1, 7) and np.array_equal(rows[0], q)
    assert slow_path(q, q + 0.3, 0.3, 100.0).shape[0] == int(np.ceil(100 * np.pi / 2))
    with pytest.raises(ValueError):
        slow_path(q, q + 0.1, 0.0, 100.0)
