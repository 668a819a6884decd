"""How much of a changed arm's lost tracking comes back by adapting (issue 29).

    python -m analysis.adaptation --json docs/results/adaptation/summary.json   # ~1 h, 1 core
    python -m analysis.adaptation --variants worn --runs 5 20 --scratch-iterations 3000

Offline analysis, not a service (like analysis/ablation.py, whose in-process `Bench` it uses):
per changed arm (services/robot_emulator/variants.py) it plays the three lockstep study paths,
which no adaptation or training set contains, with the paper's law at k = 0.4 and reports the
mean per-joint l2 reduction of
- `nominal`: the nominal models (trained on the nominal arm) on the changed arm;
- `adapted_<n>`: those models adapted (services/inference/adapt.py) with n new runs of the
  training generator's families, 25 s each, on the changed arm, and the compute it took;
- `scratch`: models trained from scratch on the changed arm with the nominal models' recipe
  (the same 500 + 100 trajectory set spec, the same iterations), cached in --work;
- `ilc`: robot ILC from q_d on the changed arm (8 iterations): the limit.

`recovery_pct` (per variant, the learned model that adapts best at the largest n) is the adapted
reduction as a share of the from-scratch one, the issue's definition; `gap_closed_pct` is the
stricter share of the ground the change lost that adapting won back,
(adapted - nominal) / (scratch - nominal).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from analysis.ablation import STUDY_NAMES, Bench
from services.coordinator.results.adaptation import study_markdown
from services.coordinator.science import trajectories as tj
from services.coordinator.science.adaptation import mean_over_paths, recovery
from services.coordinator.science.metrics import mean_improvement, tracking_error
from services.coordinator.science.robot_ilc import RobotIlcConfig, robot_ilc
from services.coordinator.science.studies import STUDIES
from services.inference.adapt import AdaptConfig, adapt_model
from services.inference.feedforward import brnn_filter
from services.inference.linear import fit_linear
from services.inference.models import load_checkpoint, save_checkpoint
from services.inference.train import TrainConfig, train
from services.robot_emulator.variants import variant_config
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.robot_description import ArmDescription, load_arm

MODELS = ("inverse", "linear")  # the best learned filter (issue 23) and the linear baseline
LEARNED = ("inverse",)


@dataclass(frozen=True)
class Setup:
    variants: tuple[str, ...] = ("payload-2kg", "unit-1", "worn")
    runs: tuple[int, ...] = (5, 10, 20)
    nominal: str = "runs/full/models"
    seed: int = 5  # the evaluation plant's seed (the measurement)
    adapt_set_seed: int = 1  # the new runs' generator set (the nominal set is seed 0)
    scratch_iterations: int = 10000  # the paper-scale nominal models' iterations
    scratch_scale: float = 1.0  # of the nominal set's 100 + 400 + 100 trajectories (smoke runs)
    ilc_iterations: int = 8
    gain: float = 0.4  # the paper's law (analysis/ablation.py GAIN)


def collect(bench: Bench, root: Path, spec: tj.TrainingSetSpec) -> Dataset:
    """The open-loop responses of `spec`'s trajectories (resumes: written ones are kept)."""
    items = spec.items()
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items]
    gen = {"params": asdict(spec.params), "set_seed": spec.seed, "adaptation": True}
    ds = Dataset.open_or_create(root, RobotRecord.from_arm(bench.arm), 100.0, gen, records)
    done = set(ds.completed())
    for item in items:
        if item.id not in done:
            q_d = tj.generate(item, bench.arm, spec.params)
            ds.write(item.id, q_d, bench.open_loop(q_d))
    return ds


def new_runs_spec(n: int, seed: int) -> tj.TrainingSetSpec:
    """n trajectories in the nominal set's proportions (1/6 random, 1/6 segments)."""
    k = max(1, n // 6)
    return tj.TrainingSetSpec(k, n - 2 * k, seed=seed, n_segments=k)


def scratch_models(bench: Bench, work: Path, setup: Setup) -> dict:
    """Models trained on the changed arm with the nominal recipe (cached in `work`)."""
    paths = {m: work / f"scratch-{m}.pt" for m in MODELS}
    busy = work / "TRAINING"  # another process (--scratch-only) is training them: wait
    while busy.exists() and not all(p.is_file() for p in paths.values()):
        time.sleep(30)
    if all(p.is_file() for p in paths.values()):
        return {m: load_checkpoint(p)[0] for m, p in paths.items()}
    work.mkdir(parents=True, exist_ok=True)
    busy.write_text(str(os.getpid()))
    try:
        return _train_scratch(bench, work, setup, paths)
    finally:
        busy.unlink(missing_ok=True)


def _train_scratch(bench: Bench, work: Path, setup: Setup, paths: dict) -> dict:
    k = max(1, round(100 * setup.scratch_scale))
    ds = collect(bench, work / "scratch-data", tj.TrainingSetSpec(k, 4 * k, 0, n_segments=k))
    linear, meta = fit_linear(ds)
    save_checkpoint(paths["linear"], linear, meta)
    _, nominal_meta = load_checkpoint(Path(setup.nominal) / "inverse.pt")
    tc = TrainConfig(iterations=setup.scratch_iterations)
    result = train(ds, nominal_meta.config, tc, progress=True)
    save_checkpoint(paths["inverse"], result.model, result.meta)
    out = {"linear": linear, "inverse": result.model}
    print(f"scratch inverse: {result.seconds:.0f} s", file=sys.stderr, flush=True)
    return out


def score(bench: Bench, filters: dict, paths: dict, bases: dict) -> dict:
    """Per filter and path: the l2 reduction of the law with that filter's feedforward."""
    out: dict = {}
    for name, model in filters.items():
        out[name] = {}
        for study, q_d in paths.items():
            actual = bench.closed_loop(q_d, brnn_filter(model, q_d))
            out[name][study] = mean_improvement(bases[study], tracking_error(actual, q_d))
    return out


def variant(name: str, setup: Setup, work: Path, arm: ArmDescription) -> dict:
    bench = Bench(variant_config(name, seed=setup.seed), arm)
    paths = {s: STUDIES.get_or_fail(s).desired(arm) for s in STUDY_NAMES}
    bases = {s: tracking_error(bench.closed_loop(q, q), q) for s, q in paths.items()}
    nominal = {m: load_checkpoint(Path(setup.nominal) / f"{m}.pt") for m in MODELS}
    filters = {f"nominal_{m}": model for m, (model, _) in nominal.items()}
    compute: dict = {}
    for n in setup.runs:
        ds = collect(bench, work / f"new-{n}", new_runs_spec(n, setup.adapt_set_seed))
        for m, (model, meta) in nominal.items():
            adapted = adapt_model(model, meta, ds, AdaptConfig(), source=f"{setup.nominal}/{m}.pt")
            filters[f"adapted_{n}_{m}"] = adapted.model
            compute[f"{n}_{m}"] = {"seconds": adapted.cpu_seconds, "wall_s": adapted.seconds,
                                   "setting": adapted.setting}  # fmt: skip
            print(f"{name} n={n} {m}: {adapted.setting}, {adapted.cpu_seconds:.1f} CPU s, "
                  f"held-out MSE {adapted.nominal_holdout_mse:.3g} -> {adapted.holdout_mse:.3g}",
                  file=sys.stderr, flush=True)  # fmt: skip
    ilc = {}
    for s, q_d in paths.items():
        u = robot_ilc(bench.open_loop, q_d, clamp=bench.clamp,
                      config=RobotIlcConfig(setup.ilc_iterations)).input  # fmt: skip
        ilc[s] = mean_improvement(bases[s], tracking_error(bench.closed_loop(q_d, u), q_d))
    for m, model in scratch_models(bench, work / "scratch", setup).items():
        filters[f"scratch_{m}"] = model
    out = {"reduction": score(bench, filters, paths, bases) | {"ilc": ilc}, "compute": compute}
    out |= summarise(out, setup)
    bench.sim.close()
    return out


def summarise(res: dict, setup: Setup) -> dict:
    """recovery_pct, gap_closed_pct, runs and compute_s of the best adapted learned model."""
    red, n = res["reduction"], max(setup.runs)
    best = max(LEARNED, key=lambda m: mean_over_paths(red[f"adapted_{n}_{m}"]))
    keys = ("nominal", f"adapted_{n}", "scratch")
    back = recovery(*(mean_over_paths(red[f"{k}_{best}"]) for k in keys))
    return {
        "model": best,
        "recovery_pct": back.recovery_pct,
        "gap_closed_pct": back.gap_closed_pct,
        "runs": n,
        "compute_s": sum(res["compute"][f"{n}_{m}"]["seconds"] for m in MODELS),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.adaptation", description=__doc__)
    p.add_argument("--variants", nargs="*", default=list(Setup.variants))
    p.add_argument("--runs", nargs="*", type=int, default=list(Setup.runs))
    p.add_argument("--nominal", default=Setup.nominal, help="the nominal models' directory")
    p.add_argument("--scratch-iterations", type=int, default=Setup.scratch_iterations)
    p.add_argument("--scratch-scale", type=float, default=Setup.scratch_scale)
    p.add_argument("--work", type=Path, default=Path("runs/adapt"))
    p.add_argument("--json", type=Path, help="write the results here too")
    p.add_argument("--scratch-only", action="store_true", help="train and cache those only")
    p.add_argument("--merge", nargs="*", type=Path, help="join these results (one per variant)")
    args = p.parse_args(argv)
    if args.merge:  # the variants were run as one process each
        docs = [json.loads(f.read_text()) for f in args.merge]
        doc = {"setup": docs[0]["setup"], "variants": {}}
        for d in docs:
            doc["variants"] |= d["variants"]
        doc["setup"]["variants"] = list(doc["variants"])
        if args.json:
            args.json.write_text(json.dumps(doc, indent=2))
        print(study_markdown(doc))
        return 0
    setup = Setup(tuple(args.variants), tuple(args.runs), args.nominal,
                  scratch_iterations=args.scratch_iterations,
                  scratch_scale=args.scratch_scale)  # fmt: skip
    arm, results = load_arm(), {}
    if args.scratch_only:  # the long part (an hour per variant), e.g. one process per variant
        for name in setup.variants:
            bench = Bench(variant_config(name, seed=setup.seed), arm)
            scratch_models(bench, args.work / name / "scratch", setup)
        return 0
    for name in setup.variants:
        t0 = time.monotonic()
        results[name] = variant(name, setup, args.work / name, arm)
        results[name]["seconds"] = time.monotonic() - t0
        print(f"{name}: {json.dumps({k: v for k, v in results[name].items() if k != 'reduction'})}",
              file=sys.stderr, flush=True)  # fmt: skip
        if args.json:  # after every variant: a long run loses nothing when stopped
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(
                json.dumps({"setup": asdict(setup), "variants": results}, indent=2)
            )
    print(study_markdown({"setup": asdict(setup), "variants": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
