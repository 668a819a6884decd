"""Measure the fit check (services/inference/fit_check.py) on nominal and changed arms.

    python -m analysis.fit_check --models runs/full/models \
        --dataset runs/full/data/train --studies runs/full/studies \
        --json docs/results/adaptation/fit_check.json --md docs/results/adaptation/fit_check.md

Offline, like analysis/ablation.py: the emulator's physics (`SeaArm`) in this process, the
coordinator's study paths and control law, the paper-scale models. Two sets of runs, on
different paths:

- **calibration** (`--calibrate-seeds`, `--calibrate-set`): nominal plants only, paths of
  the training generator (its family mix, set seeds no training or adaptation set uses),
  each tracked with three feedforwards (baseline q_f = q_d, the linear filter, the BRNN).
  The thresholds (`fit_check.THRESHOLDS`) are chosen from these alone: `MARGIN` x the
  `QUANTILE` of each model's worst-joint ratio; the script prints what it derives.
- **evaluation**: per plant (nominal on plant seeds 1-5, each changed arm of
  services/robot_emulator/variants.py), the three lockstep study paths and the generator
  paths of another set seed (`--eval-set`), the same three feedforwards; `--studies` adds the
  nominal runs the paper-scale studies saved (every method, over Zenoh). Every run is judged
  with the thresholds in the code.

Checkpoints without a per-joint promise get it from `--dataset` (their own test
trajectories), in memory only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from services.coordinator.science import trajectories as tj
from services.coordinator.science.control import track
from services.coordinator.science.studies import STUDIES
from services.inference.feedforward import brnn_filter
from services.inference.fit_check import THRESHOLDS, Promise, check_fit, test_set_promise
from services.inference.kind_registry import get_kind
from services.inference.models import load_checkpoint
from services.robot_emulator.sea_arm import SeaArm
from services.robot_emulator.variants import variant_config
from shared.dataset import Dataset
from shared.robot_description import load_arm

KINDS = ("forward", "inverse", "linear")
STUDY_NAMES = ("sinusoid", "random", "cartesian")
ARM = load_arm()
QUANTILE, MARGIN = 0.95, 1.1  # how THRESHOLDS are chosen from the calibration runs


def load_models(directory: Path, dataset: Path | None) -> dict:
    out = {}
    for kind in KINDS:
        model, meta = load_checkpoint(directory / f"{kind}.pt", ARM.fingerprint())
        model = model.to(get_kind(kind).dtype).eval()
        if not meta.test_mse_per_joint and dataset is not None:
            per_joint = test_set_promise(model, meta, Dataset.open(dataset))
            meta = dataclasses.replace(meta, test_mse_per_joint=per_joint)
        out[kind] = (model, Promise.of(meta))
    return out


def judge(models: dict, command: np.ndarray, measured: np.ndarray) -> dict:
    fits = {k: check_fit(m, p, command, measured, name=k) for k, (m, p) in models.items()}
    return {
        "ratio": {k: round(f.ratio, 4) for k, f in fits.items()},
        "joint": {k: ARM.joint_names[f.worst_joint] for k, f in fits.items()},
        "mean_ratio": {k: round(f.mean_ratio, 4) for k, f in fits.items()},
        "joint_ratios": {k: [round(float(x), 3) for x in f.joint_ratios] for k, f in fits.items()},
        "flagged": {k: not f.fits for k, f in fits.items()},
    }


def clamp(u: np.ndarray) -> np.ndarray:
    return np.clip(u, ARM.lower, ARM.upper)


def generator_paths(set_seed: int, n: int, samples: int) -> dict[str, np.ndarray]:
    """`n` paths of the training generator in its family mix (4 sinusoid : 1 random :
    1 segments, as the paper-scale set's 400 / 100 / 100), from set seed `set_seed`."""
    n_random = n_segments = max(1, n // 6)
    spec = tj.TrainingSetSpec(n_random=n_random, n_sinusoid=n - 2 * n_random,
                              n_segments=n_segments, seed=set_seed,
                              params=tj.GeneratorParams(n_samples=samples))  # fmt: skip
    return {f"set{set_seed}/{i.id}": tj.generate(i, ARM, spec.params) for i in spec.items()}


def study_paths(samples: int) -> dict[str, np.ndarray]:
    return {s: STUDIES.get_or_fail(s).desired(ARM, samples) for s in STUDY_NAMES}


def plant_runs(models: dict, variant: str, seed: int, paths: dict, role: str) -> list[dict]:
    rows = []
    with SeaArm(variant_config(variant, seed=seed), ARM) as sim:
        for name, q_d in paths.items():
            feedforwards = {
                "baseline": q_d,
                "linear": brnn_filter(models["linear"][0], q_d),
                "brnn": brnn_filter(models["inverse"][0], q_d),
            }
            for method, q_f in feedforwards.items():
                sim.reset(q_d[0])
                step = lambda c: sim.tick(clamp(c))[0]  # noqa: E731
                run = track(step, q_d, clamp(q_f), 0.4, initial=sim.true_state[0])
                verdict = judge(models, run.command, run.actual)
                where = {"role": role, "variant": variant, "seed": seed, "path": name,
                         "kind": _kind(name), "method": method}  # fmt: skip
                rows.append(where | verdict)
    return rows


def _kind(path: str) -> str:
    return "study" if path in STUDY_NAMES else "generator"


def saved_runs(models: dict, directory: Path) -> list[dict]:
    """The nominal runs of the paper-scale studies as saved (every method, over Zenoh)."""
    rows = []
    for study in STUDY_NAMES:
        data = np.load(directory / f"{study}.npz")
        for method in sorted({k.split("/")[0] for k in data.files if "/" in k}):
            verdict = judge(models, data[f"{method}/command"], data[f"{method}/actual"])
            rows.append({"role": "evaluation", "variant": "nominal (paper-scale studies, Zenoh)",
                         "seed": None, "path": study, "kind": "study", "method": method,
                         **verdict})  # fmt: skip
    return rows


def calibrated_thresholds(rows: list[dict]) -> dict:
    """Per kind: the calibration runs' worst-joint ratio quantiles and MARGIN x QUANTILE."""
    out = {}
    for k in KINDS:
        x = np.array([r["ratio"][k] for r in rows if r["role"] == "calibration"])
        if x.size:
            q = {f"q{int(100 * p)}": _round(np.quantile(x, p)) for p in (0.5, 0.9, 0.95, 0.98)}
            out[k] = {"runs": int(x.size), **q, "max": _round(x.max()),
                      "derived": _round(MARGIN * np.quantile(x, QUANTILE))}  # fmt: skip
    return out


def summary(rows: list[dict]) -> dict:
    out: dict = {}
    for key in dict.fromkeys((r["role"], r["variant"]) for r in rows):
        mine = [r for r in rows if (r["role"], r["variant"]) == key]
        entry = {
            "role": key[0],
            "runs": len(mine),
            "seeds": sorted({r["seed"] for r in mine if r["seed"] is not None}),
        }
        for k in KINDS:
            x = np.array([r["ratio"][k] for r in mine])
            stats = (x.min(), np.median(x), x.max(), _pct([r["flagged"][k] for r in mine]))
            entry[k] = dict(zip(("min", "median", "max", "flagged_pct"), map(_round, stats),
                                strict=True))  # fmt: skip
            joints = [r["joint"][k] for r in mine]
            entry[k]["worst_joint_mode"] = max(set(joints), key=joints.count)
        entry["any_model_flagged_pct"] = _pct([any(r["flagged"].values()) for r in mine])
        by_path = {}
        for p in dict.fromkeys(r["path"] for r in mine):
            by_path[p] = _pct([any(r["flagged"].values()) for r in mine if r["path"] == p])
        entry["by_path_any_flagged_pct"] = by_path
        for kind in ("study", "generator"):
            flags = [any(r["flagged"].values()) for r in mine if r["kind"] == kind]
            if flags:
                entry[f"{kind}_paths_any_flagged_pct"] = _pct(flags)
        out[f"{key[1]} [{key[0]}]"] = entry
    return out


def _round(x: float) -> float:
    return round(float(x), 3)


def _pct(flags: list[bool]) -> float:
    return round(100 * float(np.mean(flags)), 1)


def markdown(summ: dict) -> str:
    head = "| plant | runs | " + " | ".join(f"{k} min / median / max (flagged)" for k in KINDS)
    lines = [head + " | any model flagged: study paths / generator paths |",
             "|---|---|" + "---|" * (len(KINDS) + 1)]  # fmt: skip
    for name, e in summ.items():
        cells = [
            f"{e[k]['min']:.2f} / {e[k]['median']:.2f} / {e[k]['max']:.2f} "
            f"({e[k]['flagged_pct']:.0f} %)"
            for k in KINDS
        ]
        by = " / ".join(
            f"{e[f'{kind}_paths_any_flagged_pct']:.0f} %"
            if f"{kind}_paths_any_flagged_pct" in e else "-"
            for kind in ("study", "generator")
        )  # fmt: skip
        lines.append(f"| {name} | {e['runs']} | " + " | ".join([*cells, by]) + " |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, required=True, help="forward.pt, inverse.pt, linear.pt")
    p.add_argument("--dataset", type=Path, help="their training data (per-joint promise)")
    p.add_argument("--studies", type=Path, help="saved paper-scale studies (nominal, Zenoh)")
    p.add_argument("--calibrate-seeds", type=int, nargs="*", default=[6, 7],
                   help="nominal plant seeds of the calibration runs")  # fmt: skip
    p.add_argument("--calibrate-set", type=int, default=20, help="first generator set seed "
                   "of the calibration paths (one set per plant seed)")  # fmt: skip
    p.add_argument("--calibrate-paths", type=int, default=30, help="paths per calibration seed")
    p.add_argument("--eval-set", type=int, default=30, help="generator set seed of the "
                   "evaluation's generator paths")  # fmt: skip
    p.add_argument("--eval-paths", type=int, default=6)
    p.add_argument("--nominal-seeds", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    p.add_argument(
        "--variants",
        nargs="*",
        default=["payload-2kg:1,5", "worn:1,5", "unit-1:1,3,5", "unit-2:5", "unit-3:5"],
    )
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--json", type=Path)
    p.add_argument("--md", type=Path, help="write the summary table here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    models = load_models(args.models, args.dataset)
    rows = saved_runs(models, args.studies) if args.studies else []
    evaluation = study_paths(args.samples) | generator_paths(
        args.eval_set, args.eval_paths, args.samples
    )
    plants = [
        (
            "calibration",
            "nominal",
            s,
            generator_paths(args.calibrate_set + i, args.calibrate_paths, args.samples),
        )
        for i, s in enumerate(args.calibrate_seeds)
    ]
    plants += [("evaluation", "nominal", s, evaluation) for s in args.nominal_seeds]
    for spec in args.variants:
        name, seeds = spec.split(":")
        plants += [("evaluation", name, int(s), evaluation) for s in seeds.split(",")]
    t0 = time.monotonic()
    for role, variant, seed, paths in plants:
        rows += plant_runs(models, variant, seed, paths, role)
        print(f"{role} {variant} seed {seed}: {time.monotonic() - t0:.0f} s", flush=True)
        result = {
            "statistic": "worst-joint",
            "thresholds": THRESHOLDS,
            "calibration": calibrated_thresholds(rows),
            "rule": f"{MARGIN} x the q{int(100 * QUANTILE)} of the calibration runs",
            "samples": args.samples,
            "seconds": round(time.monotonic() - t0, 1),
            "summary": summary(rows),
            "runs": rows,
        }
        if args.json:  # after every plant: a long run loses nothing when stopped
            args.json.write_text(json.dumps(result, indent=1))
    print(json.dumps(calibrated_thresholds(rows), indent=1))
    table = markdown(summary(rows))
    print(table)
    if args.md:
        args.md.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
