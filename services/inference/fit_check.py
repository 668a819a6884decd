"""Does a model still fit the robot? Its prediction error on a run against its test-set promise.

    promise = Promise.of(meta)                             # what it achieved on its test set
    fit = check_fit(model, promise, command, measured)     # one run: q_c, q (N, J) rad
    fit.ratio, fit.fits                                    # 3.4, False: "no longer fits"

Every tracked run (a study's methods, `track`, teleop) is a record of the plant's input q_c
(whatever produced it, feedback included) and its output q, the same pairs the models were
trained on. The forward model predicts q from q_c, the inverse models (BRNN, linear FIR)
predict q_c from q; a model that fits the robot predicts the run about as well as it
predicted its own held-out test trajectories. A changed arm (a payload, another unit, a worn
gearbox) moves the output by an amount none of the models learned, so their prediction error
rises above what they promised.

The statistic (`fit_figure`):

    ratio_j   = the run's prediction MSE_j / the model's test MSE_j   (the promise, per joint)
    allowance = spread * exp(slope * (speed - REFERENCE_SPEED))       (bounded, per kind)
    figure    = max over joints of ratio_j, / allowance

- the promise is per joint (`CheckpointMeta.test_mse_per_joint`; checkpoints written before
  it have one figure for all joints, used for every joint);
- the worst joint decides, so a change that moves one wrist is not averaged away by six
  joints that did not change; the joint is reported with the figure;
- the allowance is what the nominal arm's runs reach at that speed: the models' error grows
  with how fast the arm moves (on the nominal arm the forward model's worst joint reaches
  3.9x its test MSE on a fast path of the training generator, at most 1.6x on the slower
  study paths); speed is the run's rms joint speed (rad/s, mean over joints, `run_speed`).

A figure of 1 is the most any nominal calibration run reached; a model no longer fits above
`MARGIN` (1.1). The constants (`CALIBRATION`, per model kind: the least-squares slope of log
worst-joint ratio on speed, and the highest worst-joint ratio under it) were chosen from
nominal runs only, on paths the evaluation does not use: tracked runs of training-generator
paths on the nominal arm (analysis/fit_check.py). A slope and spread per joint fit those runs
more tightly but did not carry over to fresh paths (39 % of the nominal runs of new generator
paths over); the distributions and what they detect are in
docs/results/adaptation/fit_check.md.

Plain numpy/torch: no Zenoh, no service; the inference service's `fit` query runs it on the
models it has loaded (service.py), the coordinator calls that after every tracked run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from services.inference.kind_registry import get_kind
from services.inference.models import CheckpointMeta, predict_trajectory


@dataclass(frozen=True)
class Calibration:
    """What the nominal arm's runs reach on a model's worst joint at a given speed: at most
    spread * exp(slope * (speed - REFERENCE_SPEED)) times the model's test MSE."""

    slope: float  # per rad/s of run speed
    spread: float  # the highest worst-joint ratio of the calibration runs, at REFERENCE_SPEED

    def allowance(self, speed: float) -> float:
        """The worst-joint ratio a nominal run of `speed` (rad/s) may reach."""
        lo, hi = (math.log(b) for b in DIFFICULTY_BOUNDS)
        exponent = self.slope * (float(speed) - REFERENCE_SPEED)
        return self.spread * math.exp(min(max(exponent, lo), hi))


# Chosen from nominal runs only (docs/results/adaptation/fit_check.md, analysis/fit_check.py):
# 180 tracked runs (three feedforwards) of 60 training-generator paths on nominal plant seeds
# 6 and 7, no study path among them; measured 2026-12-20 with the paper-scale models.
CALIBRATION = {
    "forward": Calibration(1.08, 3.28),
    "inverse": Calibration(0.22, 3.98),
    "linear": Calibration(1.49, 3.61),
}
UNCALIBRATED = Calibration(0.0, 4.0)  # any other kind: about the calibrated kinds' highest
# worst-joint ratio, at any speed
MARGIN = 1.1  # a model of any kind no longer fits when its figure is over this
REFERENCE_SPEED = 0.25  # rad/s at which the allowance is the spread (the study paths run at
# 0.23-0.38 rad/s, the training generator's paths at 0.12-0.56, median 0.42)
DIFFICULTY_BOUNDS = (0.25, 4.0)  # a still or a very fast run is judged within these
SPEED_LAG = 10  # ticks the speed is measured over (0.1 s: sensor noise averages out)
STATISTIC = "worst-joint/allowance"  # what FitResult.ratio is, in every FitReply entry
MIN_SAMPLES = 200  # a run shorter than this says nothing: 2 s at 100 Hz


@dataclass(frozen=True)
class Promise:
    """What a model achieved on its own held-out test set, rad^2."""

    test_mse: float  # all joints
    per_joint: tuple[float, ...] = ()  # per joint, () for checkpoints written before it

    @staticmethod
    def of(meta: CheckpointMeta) -> Promise:
        """The checkpoint's figures. Per-joint figures that do not average to its test_mse
        (a meta whose test_mse was replaced after training, e.g. by an adaptation's
        held-out figure) keep their shape, scaled to test_mse: test_mse is the promise."""
        total = float(meta.test_mse)
        per = np.asarray(meta.test_mse_per_joint, float)
        if per.size and np.all(np.isfinite(per)) and per.mean() > 0 and math.isfinite(total):
            per = per * (total / per.mean())
        return Promise(total, tuple(float(x) for x in per))

    def joints(self, n: int) -> np.ndarray:
        """The promise per joint (n values): the per-joint figures, or the one figure."""
        if len(self.per_joint) == n:
            return np.asarray(self.per_joint, float)
        return np.full(n, float(self.test_mse))

    @property
    def usable(self) -> bool:
        vals = [self.test_mse, *self.per_joint]
        return all(math.isfinite(v) and v > 0 for v in vals)


@dataclass(frozen=True)
class FitResult:
    """One model on one run."""

    model: str  # its kind: "forward", "inverse", "linear", ...
    ratio: float  # the figure: max over joints of (run MSE / test MSE) / allowance
    threshold: float
    run_mse: tuple[float, ...]  # per joint, rad^2
    promise_mse: tuple[float, ...]  # per joint, rad^2
    samples: int  # samples the statistic was taken over
    speed: float = 0.0  # rad/s, the run's rms joint speed (`run_speed`)
    allowance: float = 1.0  # the worst-joint ratio a nominal run of that speed may reach

    @property
    def fits(self) -> bool:
        return self.ratio <= self.threshold

    @property
    def joint_ratios(self) -> np.ndarray:
        """Per joint, run MSE / test MSE."""
        return np.asarray(self.run_mse) / np.asarray(self.promise_mse)

    @property
    def worst_joint(self) -> int:
        """Index of the joint whose ratio is the figure's."""
        return int(np.argmax(self.joint_ratios))

    @property
    def worst_ratio(self) -> float:
        """That joint's run MSE / test MSE, before the allowance."""
        return float(np.max(self.joint_ratios))

    @property
    def mean_ratio(self) -> float:
        """The mean over joints (the statistic before the worst joint): for context only."""
        return float(np.mean(self.joint_ratios))

    def to_dict(self, joint_names: tuple[str, ...] = ()) -> dict:
        """The FitReply entry; `joint` names the worst joint when `joint_names` are given."""
        j = self.worst_joint
        joint = joint_names[j] if j < len(joint_names) else str(j)
        return {
            "model": self.model, "ratio": self.ratio, "threshold": self.threshold,
            "fits": self.fits, "statistic": STATISTIC, "worst_joint": j, "joint": joint,
            "worst_ratio": self.worst_ratio, "speed": self.speed, "allowance": self.allowance,
            "mean_ratio": self.mean_ratio, "run_mse": list(self.run_mse),
            "promise_mse": list(self.promise_mse), "samples": self.samples,
        }  # fmt: skip


def run_speed(measured: np.ndarray, rate_hz: float) -> float:
    """The run's rms joint speed, rad/s: per joint over `SPEED_LAG`-tick differences of q,
    then the mean over joints."""
    q = np.asarray(measured, float)
    lag = min(SPEED_LAG, len(q) - 1)
    if lag < 1:
        return 0.0
    v = (q[lag:] - q[:-lag]) * (rate_hz / lag)
    return float(np.sqrt((v**2).mean(axis=0)).mean())


def allowance(kind: str, speed: float) -> float:
    """The worst-joint ratio a nominal run of `speed` (rad/s) may reach for a `kind` model."""
    return CALIBRATION.get(kind, UNCALIBRATED).allowance(speed)


def fit_figure(kind: str, joint_ratios: np.ndarray, speed: float) -> float:
    """The statistic: max over joints of (run MSE_j / test MSE_j), over the allowance."""
    return float(np.max(np.asarray(joint_ratios, float))) / allowance(kind, speed)


def threshold_for(kind: str, override: float = 0.0) -> float:
    """The figure above which a model of `kind` no longer fits: MARGIN for every kind (the
    allowance is what differs by kind); `override` > 0 wins."""
    return float(override) if override > 0 else MARGIN


def run_mse(model: torch.nn.Module, command: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Per-joint MSE (rad^2) of the model's prediction on one run, (J,).

    Forward role: q predicted from q_c; inverse role: q_c predicted from q (rows as in
    models.forward_windows: response row t is the state one tick after command row t)."""
    forward = get_kind(model.config.kind).role == "forward"
    x, target = (command, measured) if forward else (measured, command)
    dtype = next(model.parameters(), torch.zeros(0)).dtype  # the dtype the model runs in
    xt = torch.as_tensor(np.asarray(x, float), dtype=dtype)
    with torch.no_grad():
        pred = predict_trajectory(model, xt).double().numpy()
    return ((pred - np.asarray(target, float)) ** 2).mean(axis=0)


def check_fit(
    model: torch.nn.Module,
    promise: Promise,
    command: np.ndarray,
    measured: np.ndarray,
    threshold: float = 0.0,
    name: str | None = None,
) -> FitResult:
    """One model's prediction error on one run (q_c, q: N x J rad) against its promise;
    `threshold` 0: `MARGIN`. ValueError for arrays it cannot judge (shape,
    non-finite, too short) or a model without a test-set figure."""
    command, measured = check_run(command, measured, model.config.joints)
    if len(command) < MIN_SAMPLES:
        raise ValueError(
            f"a run of {len(command)} samples is too short to judge the fit: need {MIN_SAMPLES} "
            f"({MIN_SAMPLES / model.config.rate_hz:.1f} s)"
        )
    if not promise.usable:
        raise ValueError("the model has no test-set figure to compare with (untrained?)")
    mse = run_mse(model, command, measured)
    ref = promise.joints(len(mse))
    name = name or model.config.kind
    kind = model.config.kind
    speed = run_speed(measured, model.config.rate_hz)
    return FitResult(
        name, fit_figure(kind, mse / ref, speed), threshold_for(name, threshold),
        tuple(float(v) for v in mse), tuple(float(v) for v in ref), len(command),
        speed, allowance(kind, speed),
    )  # fmt: skip


def check_run(command, measured, joints: int) -> tuple[np.ndarray, np.ndarray]:
    """Both arrays as float (N, joints), same N, finite; ValueError (one line) otherwise."""
    out = []
    for what, a in (("command", command), ("measured", measured)):
        a = np.asarray(a)
        if a.ndim != 2 or a.shape[1] != joints:
            raise ValueError(f"{what} must be (N, {joints}), got {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise ValueError(f"{what} must be real numbers, got dtype {a.dtype}")
        a = a.astype(float)
        if not np.isfinite(a).all():
            raise ValueError(f"{what} holds NaN or inf")
        out.append(a)
    if len(out[0]) != len(out[1]):
        raise ValueError(f"command has {len(out[0])} rows, measured {len(out[1])}: not one run")
    return out[0], out[1]


def per_joint_mse(pred: torch.Tensor, target: torch.Tensor) -> tuple[float, ...]:
    """Per-joint MSE (rad^2) of predictions (M, J) against targets (M, J): the promise."""
    return tuple(float(v) for v in ((pred - target) ** 2).double().mean(0))


def check_models(
    loaded: dict, command: np.ndarray, measured: np.ndarray, threshold: float = 0.0
) -> tuple[dict[str, dict], dict[str, str]]:
    """Every model of `loaded` (name -> registry.LoadedModel: .model, .meta, .fingerprint) on
    one run: (name -> FitResult.to_dict() with its fingerprint, name -> why it was skipped).
    ValueError for a run no model can judge (shape, non-finite, too short)."""
    fits: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for name, m in loaded.items():
        promise = Promise.of(m.meta)
        if not promise.usable:
            skipped[name] = "no test-set figure in its checkpoint (untrained?)"
            continue
        fit = check_fit(m.model, promise, command, measured, threshold, name)
        fits[name] = fit.to_dict(tuple(m.meta.joint_names)) | {"fingerprint": m.fingerprint}
    return fits, skipped


def test_set_promise(model: torch.nn.Module, meta: CheckpointMeta, dataset) -> tuple[float, ...]:
    """Per-joint MSE (rad^2) of the model on its own held-out trajectories of `dataset`
    (a shared.dataset.Dataset; `meta.test_trajectories`): the per-joint promise of a
    checkpoint written before training stored it. Same windows as training's test MSE."""
    ids = list(meta.test_trajectories)
    if not ids:
        raise ValueError("the checkpoint names no test trajectories: retrain it")
    total, count = 0.0, 0
    for tr in dataset.load_arrays(ids):
        total = total + run_mse(model, tr.q_d, tr.q) * len(tr.q)
        count += len(tr.q)
    return tuple(float(v) for v in total / count)


def main(argv: list[str] | None = None) -> int:
    """python -m services.inference.fit_check CHECKPOINT --dataset DIR [--out FILE]: add the
    per-joint promise to a checkpoint written before it (its own test trajectories)."""
    import argparse
    import copy
    import dataclasses
    from pathlib import Path

    from services.inference.models import load_checkpoint, save_checkpoint
    from shared.dataset import Dataset

    p = argparse.ArgumentParser(
        prog="python -m services.inference.fit_check", description=main.__doc__
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--dataset", type=Path, required=True, help="the dataset it was trained on")
    p.add_argument("--out", type=Path, help="where to write it (default: in place, atomically)")
    args = p.parse_args(argv)
    model, meta = load_checkpoint(args.checkpoint)
    dataset = Dataset.open(args.dataset, expect_arm_fingerprint=meta.arm_fingerprint)
    if dataset.fingerprint() != meta.dataset_fingerprint:
        raise SystemExit(
            f"error: {args.dataset} is not the dataset {args.checkpoint} was trained on"
        )
    evaluated = copy.deepcopy(model).to(get_kind(meta.config.kind).dtype)  # as the service runs it
    per_joint = test_set_promise(evaluated, meta, dataset)
    meta = dataclasses.replace(meta, test_mse_per_joint=per_joint)
    out = save_checkpoint(args.out or args.checkpoint, model, meta)
    print(
        f"{out}: test MSE per joint {', '.join(f'{v:.3g}' for v in per_joint)} rad^2 "
        f"(mean {np.mean(per_joint):.4g}; test_mse {meta.test_mse:.4g})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
