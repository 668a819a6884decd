"""A linear 'robot' in numpy, and datasets of it: what the linear filter and the adaptation
tests fit (a second-order lag of the command, a sag, one tick of delay; optionally a
nonlinearity and a slow loop like Baxter's integral effort)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from services.coordinator.science.trajectories import GeneratorParams, TrainingSetSpec, generate
from services.inference.memory import with_memory
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.robot_description import load_arm

ARM = load_arm()
PARAMS = GeneratorParams(n_samples=400, hold_s=0.1, ramp_s=0.5)
SAG = np.linspace(-0.01, 0.01, ARM.dof)


def lagged(command: np.ndarray, sag: np.ndarray, pull: float = 0.12) -> np.ndarray:
    """Second-order lag of the command (`pull` per tick), a constant sag, one tick delay."""
    q = np.empty_like(command)
    v = np.zeros_like(command[0])
    x = command[0].copy()
    prev = command[0]
    for i, u in enumerate(command):
        v = 0.7 * v + pull * (prev - x)
        x = x + v
        q[i] = x + sag
        prev = u
    return q


def lagged_dataset(
    root: Path,
    nonlinear: float = 0.0,
    slow: float = 0.0,
    sag: np.ndarray = SAG,
    pull: float = 0.12,
    seed: int = 11,
    n: int = 10,
) -> Dataset:
    """n open-loop runs (3/10 random, the rest sinusoids) of the lagged plant."""
    n_random = max(1, 3 * n // 10)
    spec = TrainingSetSpec(n_random=n_random, n_sinusoid=n - n_random, seed=seed, params=PARAMS)
    items = [TrajectoryRecord(i.id, i.kind, i.seed) for i in spec.items()]
    ds = Dataset.open_or_create(root, RobotRecord.from_arm(ARM), 100.0, asdict(PARAMS), items)
    for item in spec.items():
        q_d = generate(item, ARM, PARAMS)
        q = lagged(q_d, sag, pull)
        q = q + nonlinear * np.sin(3 * q)  # a nonlinearity a linear filter cannot invert
        # a slow loop (like Baxter's integral effort): 2 s of the command's past pull the arm
        q = q + slow * (with_memory(q_d, (2.0,), 100.0)[:, 7:] - q_d)
        ds.write(item.id, q_d, q)
    return ds
