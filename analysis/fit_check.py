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
  The constants of the statistic are chosen from these alone (`calibrated_constants`, printed
  and saved, then copied into `fit_check.CALIBRATION`): per kind, the least-squares slope of
  log(worst-joint ratio) on the run's speed and the highest worst-joint ratio under it.
- **evaluation**: per plant (nominal on plant seeds 1-5, each changed arm of
  services/robot_emulator/variants.py), the three lockstep study paths and the generator
  paths of another set seed (`--eval-set`), the same three feedforwards; `--studies` adds the
  nominal runs the paper-scale studies saved (every method, over Zenoh). Every run is judged
  with the thresholds in the code.

Checkpoints without a per-joint promise get it from `--dataset` (their own test
trajectories), in memory only. `--rejudge FILE` recomputes the figures and verdicts of a saved
measurement with the constants now in the code (after they were set from its calibration).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from services.coordinator.science import trajectories as tj
from services.coordinator.science.control import track
from services.coordinator.science.studies import STUDIES
from services.inference.feedforward import brnn_filter
from services.inference.fit_check import (
    CALIBRATION,
    DIFFICULTY_BOUNDS,
    MARGIN,
    REFERENCE_SPEED,
    Promise,
    check_fit,
    fit_figure,
    test_set_promise,
    threshold_for,
)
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
        "worst_ratio": {k: round(f.worst_ratio, 4) for k, f in fits.items()},
        "speed": round(fits["forward"].speed, 5),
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


def calibrated_constants(rows: list[dict]) -> dict:
    """Per kind, from the calibration runs only: the slope of log worst-joint ratio on speed
    and the highest worst-joint ratio under it (`fit_check.Calibration`)."""
    cal = [r for r in rows if r["role"] == "calibration"]
    if len(cal) < 3:
        return {}
    v = np.array([r["speed"] for r in cal])
    lo, hi = np.log(DIFFICULTY_BOUNDS)
    out = {}
    for k in KINDS:
        y = np.log([max(r["joint_ratios"][k]) for r in cal])
        slope = float(np.polyfit(v, y, 1)[0])
        spread = float(np.exp((y - np.clip(slope * (v - REFERENCE_SPEED), lo, hi)).max()))
        out[k] = {"runs": len(cal), "slope": round(slope, 2),
                  "spread": float(np.ceil(100 * spread) / 100),
                  "raw_worst_ratio_max": _round(np.exp(y).max())}  # fmt: skip
    return out


def rejudge(rows: list[dict]) -> list[dict]:
    """The saved runs' figures and verdicts under the constants now in the code."""
    for r in rows:
        for k in KINDS:
            ratios = np.asarray(r["joint_ratios"][k])
            r["ratio"][k] = round(fit_figure(k, ratios, r["speed"]), 4)
            r["worst_ratio"][k] = float(ratios.max())
            r["joint"][k] = ARM.joint_names[int(np.argmax(ratios))]
            r["flagged"][k] = r["ratio"][k] > threshold_for(k)
    return rows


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
    p.add_argument("--models", type=Path, help="forward.pt, inverse.pt, linear.pt")
    p.add_argument("--rejudge", type=Path, help="a saved --json: recompute its verdicts")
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
    p.add_argument("--note", default="", help="saved with the result (e.g. the speed index)")
    return p.parse_args(argv)


def result(rows: list[dict], samples: int, seconds: float, measured: dict) -> dict:
    return {
        "measured": measured,
        "statistic": "worst-joint/allowance",
        "thresholds": {kind: threshold_for(kind) for kind in CALIBRATION},
        "calibration_in_code": {
            k: {"slope": c.slope, "spread": c.spread} for k, c in CALIBRATION.items()
        },
        "reference_speed": REFERENCE_SPEED,
        "calibration": calibrated_constants(rows),
        "rule": f"figure 1 = the highest calibration run; no longer fits above {MARGIN}",
        "samples": samples,
        "seconds": round(seconds, 1),
        "summary": summary(rows),
        "runs": rows,
    }


def dump(res: dict) -> str:
    """The result as JSON: indented, but one line per run (hundreds of runs)."""
    head = json.dumps({k: v for k, v in res.items() if k != "runs"}, indent=1)
    runs = ",\n".join("  " + json.dumps(r, separators=(",", ":")) for r in res["runs"])
    return head[:-2] + ',\n "runs": [\n' + runs + "\n ]\n}\n"


def host_state() -> dict:
    """When, and how loaded the host was (1-minute load average)."""
    return {"utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "load_1min": round(os.getloadavg()[0], 2)}  # fmt: skip


def finish(rows: list[dict], args: argparse.Namespace, seconds: float, measured: dict) -> None:
    if args.json:
        args.json.write_text(dump(result(rows, args.samples, seconds, measured)))
    print(json.dumps(calibrated_constants(rows), indent=1))
    table = markdown(summary(rows))
    print(table)
    if args.md:
        args.md.write_text(table + "\n")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.rejudge:
        saved = json.loads(args.rejudge.read_text())
        measured = saved.get("measured") or {"note": args.note}
        finish(rejudge(saved["runs"]), args, saved.get("seconds", 0.0), measured)
        return 0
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
    t0, measured = time.monotonic(), {"start": host_state(), "note": args.note}
    for role, variant, seed, paths in plants:
        rows += plant_runs(models, variant, seed, paths, role)
        print(f"{role} {variant} seed {seed}: {time.monotonic() - t0:.0f} s", flush=True)
        if args.json:  # after every plant: a long run loses nothing when stopped
            args.json.write_text(dump(result(rows, args.samples, 0.0, measured)))
    finish(rows, args, time.monotonic() - t0, measured | {"end": host_state()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
