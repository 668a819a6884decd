"""Inverse-model checkpoints on the three lockstep paths, in this process, with the floor.

    python -m analysis.evaluate runs/models/linear.pt runs/models/inverse.pt --seed 123

Offline analysis like analysis/ablation.py (the emulator's physics in this process, the
paper's control law at k = 0.4): per path, the mean l2 reduction of each checkpoint's
feedforward, its share of the learnable error (baseline - floor), and the floor itself (the
baseline played twice). The Cartesian path is scored per tool axis, as the report does.
"""

from __future__ import annotations

import argparse
import json

from analysis.ablation import GAIN, STUDY_NAMES, Bench
from services.coordinator.science.cartesian import tool_positions
from services.coordinator.science.metrics import (
    learnable_share,
    mean_improvement,
    noise_floor,
    tracking_error,
)
from services.coordinator.science.studies import STUDIES
from services.inference.feedforward import brnn_filter
from services.inference.models import load_checkpoint
from services.robot_emulator.config import plant_config
from shared.robot_description import load_arm


def evaluate(bench: Bench, study: str, models: dict) -> dict:
    arm = bench.arm
    q_d = STUDIES.get_or_fail(study).desired(arm)
    space = (lambda q: tool_positions(arm, q)) if study == "cartesian" else (lambda q: q)
    first, again = space(bench.closed_loop(q_d, q_d)), space(bench.closed_loop(q_d, q_d))
    target = space(q_d)
    base, floor = tracking_error(first, target), noise_floor(first, again)
    row = {"floor_pct": mean_improvement(base, floor)}
    for name, model in models.items():
        err = tracking_error(space(bench.closed_loop(q_d, brnn_filter(model, q_d))), target)
        row[name] = mean_improvement(base, err)
        row[f"{name}_share_pct"] = learnable_share(base, err, floor)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.evaluate", description=__doc__)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--seed", type=int, default=123, help="plant seed")
    p.add_argument("--plant", default="baxter")
    args = p.parse_args(argv)
    arm = load_arm()
    models = {path: load_checkpoint(path)[0].eval() for path in args.checkpoints}
    bench = Bench(plant_config(args.plant, seed=args.seed), arm)
    out = {s: evaluate(bench, s, models) for s in STUDY_NAMES}
    print(json.dumps({"gain": GAIN, "seed": args.seed, "studies": out}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
