"""Adapting trained models to a changed arm from a handful of new runs (issue 29).

    adapted = adapt_model(nominal, nominal_meta, new_runs, AdaptConfig())
    save_checkpoint("runs/models/adapted/worn/inverse.pt", adapted.model, adapted.meta)
    python -m services.inference.adapt runs/models/inverse.pt --dataset runs/data/adapt \
        --out runs/models/adapted/worn/inverse.pt

A payload, a second unit or a worn gearbox changes the plant the models learned; collecting
500 trajectories and training again takes an hour. Adapting starts from the nominal models
and uses the new runs (20 or fewer), holding a fifth of them out to choose how far to move:

- gradient-trained kinds (the GRUs) are fine-tuned: Adam from the nominal weights and
  normalisation at a lower learning rate, keeping the weights of the best held-out fit
  (early stopping; the nominal weights themselves when no step helps);
- closed-form kinds with an `adapt` entry (the linear filter) are re-fitted by recursive least
  squares from the nominal coefficients (`linear.refit_linear`), the prior's weight chosen on
  the held-out runs, then re-fitted on every run.

The nominal checkpoints are never written; the adapted model's meta names them
(`CheckpointMeta.adapted_from`).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from services.inference.kind_registry import get_kind
from services.inference.models import (
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    save_checkpoint,
)
from services.inference.splits import split_by_trajectory
from services.inference.train import TrainConfig, WindowSet, check_dataset, evaluate, train
from shared.dataset import Dataset, DatasetError, DiskFull, TrajectoryData
from shared.errors import FlextrackError
from shared.robot_description import load_arm


class AdaptError(FlextrackError, ValueError):
    """The new runs cannot adapt this model (too few, another robot's)."""


@dataclass(frozen=True)
class AdaptConfig:
    """How far adapting may move a model, and how it chooses."""

    # Fine-tuning steps at most (the held-out fit picks the best) and Adam's rate. Chosen on
    # the held-out new runs of payload-2kg (20 runs; never on the scored paths): 600 steps at
    # 1e-3 reached 5.2e-4 rad^2 (from 1.9e-3), at 3e-4 5.9e-4, 300 at 3e-4 6.8e-4, and the
    # held-out error was still falling; 800 at 1e-3 fits the 2-minute compute budget.
    iterations: int = 800
    lr: float = 1e-3
    eval_every: int = 50  # held-out evaluations (the early-stop grid)
    holdout_fraction: float = 0.2  # of the new runs, at least one
    # Candidate weights of the nominal linear fit, in samples of evidence (0: new data only).
    # The nominal fit rests on ~1e6 samples of strongly collinear features: measured on a
    # second unit's held-out run, the refit reaches the nominal's own error only from 1e8 on
    prior_samples: tuple[float, ...] = (0.0, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.eval_every < 1 or not 0 < self.holdout_fraction < 1:
            raise ValueError("iterations >= 0, eval_every >= 1, 0 < holdout_fraction < 1")


@dataclass
class Adapted:
    model: torch.nn.Module
    meta: CheckpointMeta
    method: str  # "fine-tune" or "recursive least squares"
    setting: str  # what the held-out runs chose (iterations, prior weight)
    holdout_mse: float  # rad^2 on the held-out new runs, adapted
    nominal_holdout_mse: float  # rad^2 on the same runs, the nominal model
    seconds: float  # wall time
    cpu_seconds: float = 0.0  # CPU time of this process: the compute, steadier on a busy host


def adapt_model(
    nominal: torch.nn.Module,
    meta: CheckpointMeta,
    dataset: Dataset,
    config: AdaptConfig = AdaptConfig(),
    source: str = "",
) -> Adapted:
    """The model `nominal` (with its `meta`) adapted to the arm `dataset` was recorded on.
    `source`: where the nominal checkpoint is (provenance)."""
    if dataset.robot.joint_names != tuple(meta.joint_names):
        raise AdaptError(
            f"the new runs are of joints {dataset.robot.joint_names}, the model's are "
            f"{tuple(meta.joint_names)}"
        )
    trajs = dataset.load_arrays()
    if len(trajs) < 2:
        raise AdaptError(f"adapting needs at least 2 new runs (one held out), got {len(trajs)}")
    t0, c0 = time.monotonic(), time.process_time()
    kind = get_kind(meta.config.kind)
    if kind.adapt is not None:
        out = _refit(nominal, meta, trajs, config, kind.adapt)
    else:
        out = _fine_tune(nominal, dataset, trajs, config)
    out.seconds, out.cpu_seconds = time.monotonic() - t0, time.process_time() - c0
    out.meta = _provenance(out, meta, dataset, source)
    return out


def _holdout(trajs: list[TrajectoryData], config: AdaptConfig) -> tuple[list, list]:
    ids = [t.id for t in trajs]
    train_ids, held_ids = split_by_trajectory(ids, config.holdout_fraction, config.seed)
    by_id = {t.id: t for t in trajs}
    return [by_id[i] for i in train_ids], [by_id[i] for i in held_ids]


def _mse(model: torch.nn.Module, trajs: list[TrajectoryData]) -> float:
    windows = WindowSet(trajs, model.config)
    return evaluate(model, windows, torch.arange(len(windows)))


def _refit(nominal, meta: CheckpointMeta, trajs: list, config: AdaptConfig, refit) -> Adapted:
    """Choose the prior's weight on the held-out runs, then re-fit on all of them."""
    fit_on, held = _holdout(trajs, config)
    scores = {w: _mse(refit(nominal, fit_on, w), held) for w in config.prior_samples}
    scores[math.inf] = _mse(nominal, held)  # the nominal fit itself, when nothing beats it
    weight = min(scores, key=scores.get)
    model = copy.deepcopy(nominal) if math.isinf(weight) else refit(nominal, trajs, weight)
    meta = dataclasses.replace(
        meta, train_mse=_mse(model, fit_on), iterations=0,
        test_trajectories=tuple(t.id for t in held),
    )  # fmt: skip
    return Adapted(
        model, meta, "recursive least squares",
        "nominal kept" if math.isinf(weight) else f"prior {weight:g} samples", scores[weight],
        scores[math.inf], 0.0,
    )  # fmt: skip


def _fine_tune(nominal, dataset: Dataset, trajs: list, config: AdaptConfig) -> Adapted:
    """Adam from the nominal weights on the fitting runs, the best held-out state kept (the
    nominal weights when no step beat them: `kept_iteration` 0)."""
    tc = TrainConfig(
        iterations=config.iterations, lr=config.lr, test_fraction=config.holdout_fraction,
        seed=config.seed, eval_every=config.eval_every, eval_windows=4096, keep_best=True,
        final_train_windows=5000,
    )  # fmt: skip
    result = train(dataset, nominal.config, tc, progress=False, init=nominal)
    _, held = _holdout(trajs, config)
    return Adapted(
        result.model, result.meta, "fine-tune", f"{result.kept_iteration} of "
        f"{config.iterations} steps at lr {config.lr:g}", result.meta.test_mse,
        _mse(nominal, held), 0.0,
    )  # fmt: skip


def _provenance(
    out: Adapted, nominal: CheckpointMeta, dataset: Dataset, source: str
) -> CheckpointMeta:
    return dataclasses.replace(
        out.meta,
        dataset_fingerprint=dataset.fingerprint(),
        dataset_path=str(dataset.root),
        test_mse=out.holdout_mse,
        adapted_from={
            "checkpoint": source,
            "dataset_fingerprint": nominal.dataset_fingerprint,
            "test_mse": repr(nominal.test_mse),
            "method": out.method,
            "setting": out.setting,
            "runs": str(len(dataset.completed())),
            "nominal_holdout_mse": repr(out.nominal_holdout_mse),
        },
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.inference.adapt",
        description="Adapt a trained checkpoint to the arm a (small) dataset was recorded on.",
    )
    p.add_argument("checkpoint", type=Path, help="the nominal model (never written)")
    p.add_argument("--dataset", type=Path, required=True, help="the new runs (flextrack collect)")
    p.add_argument("--out", type=Path, required=True, help="the adapted checkpoint")
    p.add_argument("--iterations", type=int, default=AdaptConfig.iterations)
    p.add_argument("--lr", type=float, default=AdaptConfig.lr)
    p.add_argument("--seed", type=int, default=AdaptConfig.seed)
    p.add_argument("--json", action="store_true", help="print one JSON object with the result")
    p.add_argument("--progress-lines", action="store_true", help="accepted; adapting is quiet")
    p.add_argument("--quiet", action="store_true", help="accepted; adapting is quiet")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.out.resolve() == args.checkpoint.resolve():
        print(
            "error: --out is the nominal checkpoint; adapting never overwrites it", file=sys.stderr
        )
        return 2
    arm = load_arm()
    try:
        nominal, meta = load_checkpoint(args.checkpoint, expect_arm_fingerprint=arm.fingerprint())
        dataset = Dataset.open(args.dataset, expect_arm_fingerprint=arm.fingerprint())
        check_dataset(dataset, tuple(arm.joint_names))
        config = AdaptConfig(iterations=args.iterations, lr=args.lr, seed=args.seed)
        adapted = adapt_model(nominal, meta, dataset, config, source=str(args.checkpoint))
        save_checkpoint(args.out, adapted.model, adapted.meta)
    except (CheckpointError, DatasetError, DiskFull, AdaptError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = {
        "kind": meta.config.kind, "checkpoint": str(args.out), "nominal": str(args.checkpoint),
        "method": adapted.method, "setting": adapted.setting, "runs": len(dataset.completed()),
        "seconds": round(adapted.seconds, 2), "cpu_seconds": round(adapted.cpu_seconds, 2),
        "holdout_mse": adapted.holdout_mse,
        "nominal_holdout_mse": adapted.nominal_holdout_mse,
    }  # fmt: skip
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"saved {args.out}: {meta.config.kind} adapted by {adapted.method} ({adapted.setting}) "
            f"on {summary['runs']} runs in {adapted.seconds:.1f} s; held-out MSE "
            f"{adapted.nominal_holdout_mse:.3e} -> {adapted.holdout_mse:.3e} rad²"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
