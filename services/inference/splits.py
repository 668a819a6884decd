"""The one train/test split rule every model kind is trained and scored with."""

from __future__ import annotations

import numpy as np


def split_by_trajectory(ids: list[str], test_fraction: float, seed: int) -> tuple[list, list]:
    """(train ids, test ids): a seeded shuffle, at least one trajectory on each side. Whole
    trajectories are held out: neighbouring windows overlap in all but one sample, so a split
    by window would leak."""
    if len(ids) < 2:
        raise ValueError(f"need at least 2 trajectories to hold one out, have {len(ids)}")
    order = np.random.default_rng(seed).permutation(len(ids))
    n_test = min(len(ids) - 1, max(1, round(test_fraction * len(ids))))
    test = sorted(ids[i] for i in order[:n_test])
    return [i for i in ids if i not in set(test)], test
