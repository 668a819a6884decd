"""Tracking-error metrics, computed the way the paper's tables are.

For an error e (N samples x D joints or axes): l2_j = sqrt(sum_t e_j(t)^2) ("the l2 norm of
the error vector over the trajectory", rad or m) and linf_j = max_t |e_j(t)|. Percent
improvement of a method over the baseline: 100 (base - method) / base, per joint, and the
mean of those over joints for a one-number summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackingError:
    l2: np.ndarray  # per joint/axis, units of the signal
    linf: np.ndarray

    @property
    def mean_l2(self) -> float:
        return float(np.mean(self.l2))

    def to_dict(self) -> dict[str, list[float]]:
        return {"l2": [float(v) for v in self.l2], "linf": [float(v) for v in self.linf]}


def tracking_error(actual: np.ndarray, desired: np.ndarray, skip: int = 0) -> TrackingError:
    """Per-column l2 and l-inf of actual - desired, ignoring the first `skip` samples."""
    actual, desired = np.asarray(actual, float), np.asarray(desired, float)
    if actual.shape != desired.shape or actual.ndim != 2:
        raise ValueError(f"need two equal N x D arrays, got {actual.shape} and {desired.shape}")
    e = (actual - desired)[skip:]
    return TrackingError(l2=np.sqrt(np.sum(e**2, axis=0)), linf=np.max(np.abs(e), axis=0))


def percent_improvement(baseline: np.ndarray, method: np.ndarray) -> np.ndarray:
    """100 (baseline - method) / baseline, elementwise; 0 where the baseline is 0."""
    baseline, method = np.asarray(baseline, float), np.asarray(method, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(baseline > 0, 100.0 * (baseline - method) / baseline, 0.0)
    return out


def mean_improvement(baseline: TrackingError, method: TrackingError) -> float:
    """Mean over joints of the per-joint l2 percent improvement (the paper's 'in average')."""
    return float(np.mean(percent_improvement(baseline.l2, method.l2)))


def noise_floor(first: np.ndarray, second: np.ndarray) -> TrackingError:
    """What one run's irreproducible part adds to its error, per column: two runs of the same
    command differ by n1 - n2, whose l2 / sqrt(2) is the l2 of one run's own noise n. A
    feedforward that removed everything repeatable would leave about this much."""
    d = (np.asarray(first, float) - np.asarray(second, float)) / np.sqrt(2.0)
    return TrackingError(l2=np.sqrt(np.sum(d**2, axis=0)), linf=np.max(np.abs(d), axis=0))


def learnable_share(baseline: TrackingError, method: TrackingError, floor: TrackingError) -> float:
    """Mean over columns of the share (%) of the learnable error (baseline l2 - floor l2) that
    the method removed: 100 at the noise floor, 0 at the baseline."""
    learnable = np.asarray(baseline.l2) - np.asarray(floor.l2)
    removed = np.asarray(baseline.l2) - np.asarray(method.l2)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(learnable > 0, 100.0 * removed / learnable, 0.0)
    return float(np.mean(share))
