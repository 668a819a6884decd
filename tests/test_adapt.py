"""Adapting a model to a changed arm (services/inference/adapt.py): it moves toward the new
arm as far as held-out new runs say, never touches the nominal model, and says where it came
from."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.inference.adapt import AdaptConfig, AdaptError, adapt_model
from services.inference.linear import fit_linear, refit_linear
from services.inference.models import ModelConfig, load_checkpoint, save_checkpoint
from services.inference.train import TrainConfig, WindowSet, evaluate, train
from tests.fakes.linear_plant import SAG, lagged_dataset

CHANGED = {"sag": SAG + 0.05, "pull": 0.08}  # a heavier, softer arm


def _state(model: torch.nn.Module) -> dict:
    return {k: v.clone() for k, v in model.state_dict().items()}


def _mse(model: torch.nn.Module, trajs: list) -> float:
    windows = WindowSet(trajs, model.config)
    return evaluate(model, windows, torch.arange(len(windows)))


def test_refit_moves_between_the_nominal_fit_and_the_new_data(tmp_path) -> None:
    nominal, _ = fit_linear(lagged_dataset(tmp_path / "nominal", n=6), window=10)
    trajs = lagged_dataset(tmp_path / "new", seed=12, n=5, **CHANGED).load_arrays()
    free = refit_linear(nominal, trajs, 0.0)
    stiff = refit_linear(nominal, trajs, 1e12)
    # no prior: the new data's own least squares fits them (nearly exactly: a linear plant)
    assert _mse(free, trajs) < 1e-3 * _mse(nominal, trajs)
    # an overwhelming prior: the nominal taps
    w = lambda m: m.fir.weight.detach().numpy()  # noqa: E731
    assert np.abs(w(stiff) - w(nominal)).max() < 1e-6 * np.abs(w(nominal)).max()
    # in between: in between
    assert _mse(free, trajs) < _mse(refit_linear(nominal, trajs, 1e5), trajs) < _mse(stiff, trajs)


def test_linear_adaptation_chooses_its_prior_on_held_out_runs(tmp_path) -> None:
    nominal, meta = fit_linear(lagged_dataset(tmp_path / "nominal", n=6), window=10)
    before = _state(nominal)
    new = lagged_dataset(tmp_path / "new", seed=12, n=5, **CHANGED)
    adapted = adapt_model(nominal, meta, new, source="models/linear.pt")
    assert adapted.holdout_mse < 0.1 * adapted.nominal_holdout_mse
    assert adapted.method == "recursive least squares" and "prior" in adapted.setting
    assert all(torch.equal(before[k], v) for k, v in nominal.state_dict().items())
    prov = adapted.meta.adapted_from
    assert prov["checkpoint"] == "models/linear.pt" and prov["runs"] == "5"
    assert prov["dataset_fingerprint"] == meta.dataset_fingerprint
    assert adapted.meta.dataset_fingerprint == new.fingerprint()
    path = save_checkpoint(tmp_path / "adapted" / "linear.pt", adapted.model, adapted.meta)
    assert load_checkpoint(path)[1].adapted_from == prov  # provenance survives a round trip


def test_fine_tuning_improves_the_held_out_fit_and_keeps_the_nominal(tmp_path) -> None:
    config = ModelConfig("inverse", 7, 10, hidden=4, layers=1, dropout=0.0, memory_s=())
    tc = TrainConfig(iterations=150, batch_size=64, eval_every=50, eval_windows=256)
    nominal = train(lagged_dataset(tmp_path / "nominal", n=6), config, tc, progress=False)
    before = _state(nominal.model)
    new = lagged_dataset(tmp_path / "new", seed=12, n=5, **CHANGED)
    cfg = AdaptConfig(iterations=100, lr=3e-3, eval_every=20)
    adapted = adapt_model(nominal.model, nominal.meta, new, cfg)
    assert adapted.method == "fine-tune"
    assert adapted.holdout_mse < 0.7 * adapted.nominal_holdout_mse
    assert all(torch.equal(before[k], v) for k, v in nominal.model.state_dict().items())
    assert adapted.meta.adapted_from["method"] == "fine-tune"


def test_fine_tuning_keeps_the_nominal_weights_when_no_step_helps(tmp_path) -> None:
    config = ModelConfig("inverse", 7, 10, hidden=4, layers=1, dropout=0.0, memory_s=())
    tc = TrainConfig(iterations=150, batch_size=64, eval_every=50, eval_windows=256)
    nominal = train(lagged_dataset(tmp_path / "nominal", n=6), config, tc, progress=False)
    same_arm = lagged_dataset(tmp_path / "same", seed=12, n=5)
    cfg = AdaptConfig(iterations=20, lr=1.0, eval_every=10)  # steps far too large to help
    adapted = adapt_model(nominal.model, nominal.meta, same_arm, cfg)
    assert adapted.setting.startswith("0 of 20")
    assert adapted.holdout_mse == pytest.approx(adapted.nominal_holdout_mse, rel=1e-5)


def test_adaptation_refuses_one_run(tmp_path) -> None:
    nominal, meta = fit_linear(lagged_dataset(tmp_path / "nominal", n=6), window=10)
    with pytest.raises(AdaptError, match="at least 2 new runs"):
        adapt_model(nominal, meta, lagged_dataset(tmp_path / "one", n=1))


def test_adapt_jobs_run_two_at_a_time_in_order_and_a_failure_starts_no_more(monkeypatch):
    """`flextrack adapt` runs its children two at a time (results in job order); the first
    failure is raised and no job queued behind it starts."""
    import threading
    import time
    from pathlib import Path

    from services.coordinator.runs import adaptation
    from services.coordinator.runs.training import TrainingFailed

    running, peak, started = [0], [0], []
    lock = threading.Lock()

    def fake_job(job, _console=None):
        with lock:
            started.append(job.kind)
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.0 if job.kind == "bad" else 0.2)
        with lock:
            running[0] -= 1
        if job.kind == "bad":
            raise TrainingFailed("adapting bad failed (exit 1): boom", 1)
        return {"kind": job.kind}

    monkeypatch.setattr(adaptation, "run_adapt_job", fake_job)
    job = lambda k: adaptation.AdaptJob(k, Path(f"{k}.pt"), Path("d"), Path(f"o/{k}.pt"))  # noqa: E731
    out = adaptation.run_adapt_jobs([job(k) for k in ("forward", "inverse", "linear")])
    assert [r["kind"] for r in out] == ["forward", "inverse", "linear"] and peak[0] == 2
    started.clear()
    with pytest.raises(TrainingFailed, match="boom"):
        adaptation.run_adapt_jobs([job(k) for k in ("bad", "inverse", "a", "b", "c")])
    assert len(started) <= 3  # the two running when it failed, at most one more
