"""End to end: generate -> collect (fake SEA-like plant) -> train both models -> use them.

The plant is a numpy discrete-time model of a lagging, coupled, delayed flexible 7-joint arm:
per joint an underdamped 2nd-order response to the command (the spring), a 2-tick transport
delay, velocity coupling between neighbouring joints and a small position-dependent
(gravity-like) torque. It stands in for the emulator so this test needs no Zenoh or PyBullet.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict

import numpy as np
import pytest
import torch
import typer
from fakes.lockstep import trajectory_response

from services.coordinator.runs.collect import collect
from services.coordinator.science.trajectories import GeneratorParams, TrainingSetSpec, generate
from services.coordinator.science.trajectories import test_random as unseen_random
from services.inference.models import (
    ModelConfig,
    load_checkpoint,
    predict_trajectory,
    save_checkpoint,
)
from services.inference.train import TrainConfig, train
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import TrajectoryResponse
from shared.robot_description import load_arm

ARM = load_arm()


class FakeSeaPlant:
    """q'' = w^2 (u(t - delay) - q) - 2 z w q' + C q' - g sin(q), integrated at 500 Hz,
    sampled at 100 Hz; row i of the response is the state one tick after command row i."""

    def __init__(self, delay: int = 2, rate_hz: float = 100.0, substeps: int = 5) -> None:
        self.w = 2 * np.pi * np.array([1.5, 1.3, 1.8, 1.6, 2.4, 2.2, 2.6])  # rad/s
        self.z = np.array([0.25, 0.2, 0.3, 0.25, 0.35, 0.3, 0.35])
        C = np.zeros((7, 7))
        for j in range(6):  # neighbours push each other through their velocities
            C[j, j + 1] = C[j + 1, j] = 1.5
        self.C = C
        self.g = np.array([0.0, 3.0, 0.0, 2.0, 0.0, 1.0, 0.0])  # rad/s^2
        self.delay, self.dt, self.substeps = delay, 1.0 / rate_hz / substeps, substeps

    def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
        """The `shared.robot.Robot` call collect makes."""
        return trajectory_response(self.play(command, start), command)

    def play(self, command: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        start = command[0] if start is None else start
        q = start.copy()
        # rest: the spring holds the gravity-like torque (steady-state offset of a real SEA)
        for _ in range(50):
            q = start - self.g * np.sin(q) / self.w**2
        v = np.zeros(7)
        out = np.empty_like(command)
        padded = np.vstack([np.repeat(command[:1], self.delay, 0), command])
        for i in range(len(command)):
            u = padded[i]  # command row i - delay
            for _ in range(self.substeps):
                a = self.w**2 * (u - q) - 2 * self.z * self.w * v + self.C @ v - self.g * np.sin(q)
                v = v + self.dt * a
                q = q + self.dt * v
            out[i] = q
        return out


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    params = GeneratorParams(n_samples=600, hold_s=0.3, ramp_s=1.0)
    spec = TrainingSetSpec(n_random=4, n_sinusoid=8, seed=11, params=params)
    items = [TrajectoryRecord(i.id, i.kind, i.seed) for i in spec.items()]
    ds = Dataset.create(tmp / "data", RobotRecord.from_arm(ARM), 100.0, asdict(params), items)
    q_d = {i.id: generate(i, ARM, params) for i in spec.items()}
    report = collect(ds, q_d, [FakeSeaPlant(), FakeSeaPlant()], progress=False)
    assert report.remaining == 0 and not report.failures
    tc = TrainConfig(iterations=150, eval_every=75, eval_windows=1024, threads=1, seed=0)
    models = {}
    for kind, hidden in (("forward", 16), ("inverse", 16)):
        cfg = dataclasses.replace(ModelConfig.default(kind), hidden=hidden)
        result = train(ds, cfg, tc, progress=False)
        path = save_checkpoint(tmp / f"{kind}.pt", result.model, result.meta)
        models[kind] = load_checkpoint(path, expect_arm_fingerprint=ARM.fingerprint())
    return ds, models, params


def test_inverse_model_as_feedforward_beats_plain_setpoints(trained) -> None:
    _ds, models, params = trained
    model, meta = models["inverse"]
    assert meta.test_mse < meta.baseline_test_mse  # held-out windows, split by trajectory
    plant = FakeSeaPlant()
    q_d = unseen_random(ARM, params)  # never in the training set
    with torch.no_grad():
        q_f = predict_trajectory(model, torch.as_tensor(q_d, dtype=torch.float32)).double().numpy()
    q_f = np.clip(q_f, ARM.lower, ARM.upper)
    base = _rms(plant.play(q_d, q_d[0]) - q_d)
    learned = _rms(plant.play(q_f, q_d[0]) - q_d)
    print(f"open-loop RMS tracking error: q_f = q_d {base:.4f} rad, q_f = BRNN(q_d) {learned:.4f}")
    assert learned < 0.5 * base


def test_forward_model_predicts_held_out_responses(trained) -> None:
    _ds, models, params = trained
    model, meta = models["forward"]
    assert meta.test_mse < meta.baseline_test_mse
    q_d = unseen_random(ARM, params)
    q = FakeSeaPlant().play(q_d, q_d[0])
    with torch.no_grad():
        pred = predict_trajectory(model, torch.as_tensor(q_d, dtype=torch.float32)).double().numpy()
    base, learned = _rms(q_d - q), _rms(pred - q)
    print(f"forward model RMS error: output = input {base:.4f} rad, GRU {learned:.4f}")
    assert learned < 0.5 * base


def test_checkpoint_traces_back_to_the_data(trained) -> None:
    ds, models, _ = trained
    for _kind, (_model, meta) in models.items():
        assert meta.dataset_fingerprint == ds.fingerprint()
        assert meta.arm_fingerprint == ARM.fingerprint() and meta.iterations == 150
        assert len(meta.test_trajectories) == 2  # 20 % of 12, whole trajectories
        assert meta.parameters > 0 and meta.joint_names == ARM.joint_names


def _cli(tmp_path):
    from services.coordinator.cli import data as cmd_data
    from services.coordinator.context import CliContext

    app = typer.Typer()

    @app.callback()
    def _root(ctx: typer.Context) -> None:
        ctx.obj = CliContext(workdir=tmp_path)

    app.registered_commands.extend(cmd_data.commands.registered_commands)
    return app


def test_train_command_runs_the_trainer_as_a_child_process(trained, tmp_path) -> None:
    import json

    from typer.testing import CliRunner

    ds, _, _ = trained
    out = tmp_path / "inverse.pt"
    argv = ["train", "inverse", "--dataset", str(ds.root), "--out", str(out)]
    res = CliRunner().invoke(_cli(tmp_path), [*argv, "--iterations", "5", "--hidden", "4"])
    assert res.exit_code == 0, res.output
    _model, meta = load_checkpoint(out, expect_arm_fingerprint=ARM.fingerprint())
    assert meta.config.hidden == 4 and meta.iterations == 5
    assert meta.dataset_fingerprint == ds.fingerprint()
    bad = CliRunner().invoke(_cli(tmp_path), ["train", "inverse", "--dataset", str(tmp_path)])
    assert bad.exit_code == 2  # the child's clear error, not a traceback
    assert json.loads(json.dumps(meta.test_trajectories)) == list(meta.test_trajectories)


def test_manipulability_command_writes_fig5(trained, tmp_path) -> None:
    from typer.testing import CliRunner

    ds, _, _ = trained
    out = tmp_path / "fig5.png"
    res = CliRunner().invoke(
        _cli(tmp_path), ["manipulability", "--dataset", str(ds.root), "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"
