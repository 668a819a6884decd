"""Data levers for the inverse filter, one at a time, and what the filter adds at rest.

    python -m analysis.levers --trajectories 200 --iterations 3000 --json runs/levers.json
    python -m analysis.levers --levers open-loop ilc-targets --ilc-iterations 8
    python -m analysis.levers --static runs/models/inverse.pt runs/models/linear.pt

Offline analysis like analysis/ablation.py (the emulator's physics in this process, the
paper's control law at k = 0.4, the studies' plant seed 123). Per lever it builds a training
set, trains the inference service's BRNN and fits its linear FIR on that same set, and scores
both on the three lockstep paths with `analysis.evaluate` (Cartesian per tool axis):

- `open-loop`: the paper's kind of data, 1/5 random, 3/5 sinusoid, 1/5 segments, centres
  home +- 0.5 rad (the coordinator's generators);
- `wider`: the same families with centres home +- 1.0 rad: does covering more of the joint
  space (the Cartesian path has W1 0.9-1.4 rad above home) help?
- `ilc-targets`: issue 23's "targets that hold the answer": for every open-loop trajectory,
  `inverse_model_ilc` on the plant with the linear FIR as learning operator finds u* with
  y(u*) ~ q_d; the filters are trained from q_d to u* (the pair is stored as q = q_d, the
  path the input is for, and q_d = u*, the command);
- `open-loop+ilc-targets`: both sets together.

`--static CHECKPOINTS` instead holds each of a few poses (home, the Cartesian path's first
samples, random poses) for 10 s and prints what the plant sags there with u = q and what each
filter adds to the held pose; on a plant whose position loop integrates (baxter) the right
answer at rest is about 0, so anything larger is the filter extrapolating.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from analysis.ablation import STUDY_NAMES, Bench
from analysis.evaluate import evaluate
from services.coordinator.science import trajectories as tj
from services.coordinator.science.cartesian import joint_path, square_path
from services.coordinator.science.robot_ilc import inverse_model_ilc
from services.inference.feedforward import brnn_filter
from services.inference.linear import fit_linear
from services.inference.models import ModelConfig, load_checkpoint
from services.inference.train import TrainConfig, train
from services.robot_emulator.config import plant_config
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.robot_description import ArmDescription, load_arm

LEVERS = ("open-loop", "wider", "ilc-targets", "open-loop+ilc-targets")
PLANT_SEED = 123  # the studies' plant (analysis.evaluate's default)


@dataclass(frozen=True)
class Setup:
    trajectories: int = 200  # per training set: 1/5 random, 3/5 sinusoid, 1/5 segments
    iterations: int = 3000  # BRNN training iterations
    ilc_iterations: int = 3  # plant trials per trajectory for the ILC targets
    set_seed: int = 3


def _spec(setup: Setup, centre_spread: float = 0.5) -> tj.TrainingSetSpec:
    n = setup.trajectories
    params = tj.GeneratorParams(centre_spread=centre_spread)
    return tj.TrainingSetSpec(n // 5, n - 2 * (n // 5), setup.set_seed, params, n // 5)


def _dataset(root: Path, arm: ArmDescription, items: list[TrajectoryRecord], gen: dict) -> Dataset:
    return Dataset.open_or_create(root, RobotRecord.from_arm(arm), 100.0, gen, items)


def collect(bench: Bench, root: Path, spec: tj.TrainingSetSpec) -> Dataset:
    """Open-loop runs of every planned trajectory not on disk yet."""
    items = spec.items()
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items]
    ds = _dataset(root, bench.arm, records, {"params": asdict(spec.params), "levers": True})
    todo = set(ds.missing())
    for item in (i for i in items if i.id in todo):
        q_d = tj.generate(item, bench.arm, spec.params)
        ds.write(item.id, q_d, bench.open_loop(q_d))
    return ds


def ilc_targets(bench: Bench, source: Dataset, root: Path, iterations: int) -> Dataset:
    """desired -> u* pairs for every trajectory of `source` (see the module docstring)."""
    linear = fit_linear(source)[0]
    records = [TrajectoryRecord(t.id, t.kind, t.seed) for t in source.items]
    gen = {"ilc_targets": {"iterations": iterations, "source": source.fingerprint()},
           "note": "q is the desired path, q_d the input ILC found for it"}  # fmt: skip
    ds = _dataset(root, bench.arm, records, gen)
    todo = set(ds.missing())
    errors = []
    for tr in (t for t in source.load_arrays() if t.id in todo):
        res = inverse_model_ilc(
            bench.open_loop, tr.q_d, lambda x: brnn_filter(linear, x), iterations, bench.clamp
        )
        errors.append(res.errors)
        ds.write(tr.id, q_d=res.input, q=tr.q_d)
    if errors:
        mean = np.mean(errors, axis=0).round(3).tolist()
        print(f"ILC targets: open-loop l2 error per trial, mean {mean} rad", file=sys.stderr)
    return ds


def merged(root: Path, parts: dict[str, Dataset], arm: ArmDescription) -> Dataset:
    """One dataset holding the trajectories of `parts` (hard links, ids prefixed)."""
    records = [
        TrajectoryRecord(f"{name}-{t.id}", t.kind, t.seed)
        for name, ds in parts.items()
        for t in ds.items
    ]
    _dataset(root, arm, records, {"merged": {n: d.fingerprint() for n, d in parts.items()}})
    for name, part in parts.items():
        for t in part.items:
            target = root / "trajectories" / f"{name}-{t.id}.npz"
            if not target.exists():
                target.hardlink_to(part.root / "trajectories" / f"{t.id}.npz")
    return Dataset.open(root)


def training_set(lever: str, bench: Bench, work: Path, setup: Setup) -> Dataset:
    open_loop = collect(bench, work / "open-loop", _spec(setup))
    if lever == "open-loop":
        return open_loop
    if lever == "wider":
        return collect(bench, work / "wider", _spec(setup, centre_spread=1.0))
    targets = ilc_targets(
        bench, open_loop, work / f"ilc-{setup.ilc_iterations}", setup.ilc_iterations
    )
    if lever == "ilc-targets":
        return targets
    return merged(
        work / f"both-{setup.ilc_iterations}", {"ol": open_loop, "ilc": targets}, bench.arm
    )


def lever_row(lever: str, bench: Bench, work: Path, setup: Setup) -> dict:
    ds = training_set(lever, bench, work, setup)
    cfg = replace(ModelConfig.default("inverse"), rate_hz=100.0)
    brnn = train(ds, cfg, TrainConfig(iterations=setup.iterations), progress=False)
    models = {"linear": fit_linear(ds)[0], "brnn": brnn.model}
    out = {s: evaluate(bench, s, models) for s in STUDY_NAMES}
    return {"studies": out, "brnn_test_mse": brnn.meta.test_mse, "trajectories": len(ds.items)}


def static_offsets(bench: Bench, models: dict, seconds: float = 10.0) -> dict:
    """Per pose: the plant's sag holding u = q, and what each filter adds to the held pose."""
    arm, n = bench.arm, round(seconds * 100)
    cart = joint_path(arm, square_path(arm))
    rng = np.random.default_rng(0)
    poses = {"home": arm.home, "cartesian start": cart[0], "cartesian 12 s": cart[1200]}
    for i in range(3):
        spread = rng.uniform(-0.5, 0.5, arm.dof)
        poses[f"random {i}"] = np.clip(arm.home + spread, arm.lower + 0.1, arm.upper - 0.1)
    out = {}
    for name, q in poses.items():
        hold = np.repeat(q[None], n, 0)
        row = {"plant_sag_rad": float(np.linalg.norm(bench.open_loop(hold)[-100:].mean(0) - q))}
        for m, model in models.items():
            row[f"{m}_offset_rad"] = float(np.linalg.norm(brnn_filter(model, hold)[n // 2] - q))
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.levers", description=__doc__)
    p.add_argument("--levers", nargs="*", default=list(LEVERS), choices=LEVERS)
    p.add_argument("--trajectories", type=int, default=Setup.trajectories)
    p.add_argument("--iterations", type=int, default=Setup.iterations)
    p.add_argument("--ilc-iterations", type=int, default=Setup.ilc_iterations)
    p.add_argument("--static", nargs="+", metavar="CHECKPOINT", help="only the rest diagnostic")
    p.add_argument("--work", type=Path, default=Path("runs/levers"))
    p.add_argument("--json", type=Path, help="write the results here too")
    args = p.parse_args(argv)
    bench = Bench(plant_config("baxter", seed=PLANT_SEED), load_arm())
    if args.static:
        models = {path: load_checkpoint(path)[0].eval() for path in args.static}
        print(json.dumps(static_offsets(bench, models), indent=2))
        return 0
    setup = Setup(args.trajectories, args.iterations, args.ilc_iterations)
    results = {}
    for lever in args.levers:
        results[lever] = lever_row(lever, bench, args.work, setup)
        print(f"{lever}: {json.dumps(results[lever])}", file=sys.stderr, flush=True)
        if args.json:  # after every lever: a long run loses nothing when stopped
            args.json.write_text(json.dumps({"setup": asdict(setup), "results": results}, indent=2))
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
