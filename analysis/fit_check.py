"""Measure the fit check (services/inference/fit_check.py) on nominal and changed arms.

    python -m analysis.fit_check --models runs/full/models \
        --dataset runs/full/data/train --studies runs/full/studies \
        --json docs/results/adaptation/fit_check.json --md docs/results/adaptation/fit_check.md

Offline, like analysis/ablation.py:
the emulator's physics (`SeaArm`) in this process, the coordinator's study paths and control
law, the paper-scale models. Per plant (nominal on several plant seeds, each changed arm of
services/robot_emulator/variants.py), every lockstep study path is tracked with three
feedforwards (baseline q_f = q_d, the linear filter, the BRNN), and each model's fit ratio
on that one 25 s run is recorded with its verdict. `--studies` adds the nominal runs the
paper-scale studies saved (every method, over Zenoh). Checkpoints without a per-joint promise
get it from `--dataset` (their own test trajectories), in memory only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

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
        "flagged": {k: not f.fits for k, f in fits.items()},
    }


def clamp(u: np.ndarray) -> np.ndarray:
    return np.clip(u, ARM.lower, ARM.upper)


def plant_runs(models: dict, variant: str, seed: int, samples: int) -> list[dict]:
    rows = []
    with SeaArm(variant_config(variant, seed=seed), ARM) as sim:
        for study in STUDY_NAMES:
            q_d = STUDIES.get_or_fail(study).desired(ARM, samples)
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
                where = {"variant": variant, "seed": seed, "study": study, "method": method}
                rows.append(where | verdict)
    return rows


def saved_runs(models: dict, directory: Path) -> list[dict]:
    """The nominal runs of the paper-scale studies as saved (every method, over Zenoh)."""
    rows = []
    for study in STUDY_NAMES:
        data = np.load(directory / f"{study}.npz")
        for method in sorted({k.split("/")[0] for k in data.files if "/" in k}):
            verdict = judge(models, data[f"{method}/command"], data[f"{method}/actual"])
            rows.append({"variant": "nominal (paper-scale studies, Zenoh)", "seed": None,
                         "study": study, "method": method, **verdict})  # fmt: skip
    return rows


def summary(rows: list[dict]) -> dict:
    out: dict = {}
    for variant in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == variant]
        entry = {
            "runs": len(mine),
            "seeds": sorted({r["seed"] for r in mine if r["seed"] is not None}),
        }
        for k in KINDS:
            x = np.array([r["ratio"][k] for r in mine])
            stats = (x.min(), np.median(x), x.max(), _pct([r["flagged"][k] for r in mine]))
            names = ("min", "median", "max", "flagged_pct")
            entry[k] = dict(zip(names, map(_round, stats), strict=True))
        entry["any_model_flagged_pct"] = _pct([any(r["flagged"].values()) for r in mine])
        by_study = {s: [any(r["flagged"].values()) for r in mine if r["study"] == s]
                    for s in STUDY_NAMES}  # fmt: skip
        entry["by_study_any_flagged_pct"] = {s: _pct(v) for s, v in by_study.items() if v}
        out[variant] = entry
    return out


def _round(x: float) -> float:
    return round(float(x), 3)


def _pct(flags: list[bool]) -> float:
    return round(100 * float(np.mean(flags)), 1)


def markdown(summ: dict) -> str:
    head = "| plant | runs | " + " | ".join(f"{k} min / median / max (flagged)" for k in KINDS)
    lines = [head + " | any model flagged | by study (sinusoid, random, cartesian) |",
             "|---|---|" + "---|" * (len(KINDS) + 2)]  # fmt: skip
    for variant, e in summ.items():
        cells = [
            f"{e[k]['min']:.2f} / {e[k]['median']:.2f} / {e[k]['max']:.2f} "
            f"({e[k]['flagged_pct']:.0f} %)"
            for k in KINDS
        ]
        by = ", ".join(f"{v:.0f} %" for v in e["by_study_any_flagged_pct"].values())
        any_flagged = f"{e['any_model_flagged_pct']:.0f} %"
        lines.append(f"| {variant} | {e['runs']} | " + " | ".join([*cells, any_flagged, by]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, required=True, help="forward.pt, inverse.pt, linear.pt")
    p.add_argument("--dataset", type=Path, help="their training data (per-joint promise)")
    p.add_argument("--studies", type=Path, help="saved paper-scale studies (nominal, Zenoh)")
    p.add_argument("--nominal-seeds", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    p.add_argument(
        "--variants",
        nargs="*",
        default=["payload-2kg:1,5", "worn:1,5", "unit-1:1,3,5", "unit-2:5", "unit-3:5"],
    )
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--json", type=Path)
    p.add_argument("--md", type=Path, help="write the summary table here")
    args = p.parse_args(argv)
    models = load_models(args.models, args.dataset)
    rows = saved_runs(models, args.studies) if args.studies else []
    plants = [("nominal", s) for s in args.nominal_seeds]
    for spec in args.variants:
        name, seeds = spec.split(":")
        plants += [(name, int(s)) for s in seeds.split(",")]
    t0 = time.monotonic()
    for variant, seed in plants:
        rows += plant_runs(models, variant, seed, args.samples)
        print(f"{variant} seed {seed}: {time.monotonic() - t0:.0f} s", flush=True)
        result = {
            "thresholds": THRESHOLDS,
            "samples": args.samples,
            "summary": summary(rows),
            "runs": rows,
        }
        if args.json:  # after every plant: a long run loses nothing when stopped
            args.json.write_text(json.dumps(result, indent=1))
    table = markdown(summary(rows))
    print(table)
    if args.md:
        args.md.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
