"""Where the tracking error left comes from: plant effects and model levers, one at a time.

    python -m analysis.ablation --trajectories 80 --json runs/ablation.json   # ~10 min, 1 core
    python -m analysis.ablation --variants baxter twin --brnn-iterations 1500

Offline analysis, not a service: it runs the emulator's physics (`SeaArm`) in this process,
generates training sets with the coordinator's generators, fits the inference service's
`linear` filter (and, with --brnn-iterations, trains its BRNN) and plays the three lockstep
studies with the paper's control law at k = 0.4. That is why it may import several services'
plain modules: it is the bench where they meet, like a notebook, and nothing imports it.

Per plant variant (the `baxter` plant, its diagnostic twin, and `baxter` with one effect
switched off) it reports, per study, the mean per-joint l2 reduction (joint space for every
study, so the numbers compare across variants; the report's Cartesian figure is per axis) of:
- `floor`: the baseline played twice (half the difference is noise): the ceiling that noise
  leaves any fixed feedforward;
- `linear_no_memory`, `linear`: the least-squares FIR over the 0.5 s window, without and with
  the slow-past channels;
- `brnn` (with --brnn-iterations): the BRNN with the slow-past channels;
- `ilc`: robot ILC from q_d (model-free, 8 iterations, the noise guard of robot_ilc.py).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from services.coordinator.science import trajectories as tj
from services.coordinator.science.control import track
from services.coordinator.science.metrics import mean_improvement, noise_floor, tracking_error
from services.coordinator.science.robot_ilc import RobotIlcConfig, robot_ilc
from services.coordinator.science.studies import STUDIES
from services.inference.feedforward import brnn_filter
from services.inference.linear import fit_linear
from services.inference.models import ModelConfig
from services.inference.train import TrainConfig, train
from services.robot_emulator.config import EmulatorConfig, plant_config
from services.robot_emulator.sea_arm import SeaArm
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.robot_description import ArmDescription, load_arm

GAIN = 0.4
STUDY_NAMES = ("sinusoid", "random", "cartesian")

# One effect off at a time (EmulatorConfig overrides), and the twin with all noise off.
VARIANTS: dict[str, tuple[str, dict]] = {
    "baxter": ("baxter", {}),
    "twin": ("twin", {}),
    "no bridge timing": ("baxter", {"bridge_period_s": 0.0, "command_latency_jitter_s": 0.0}),
    "no sensor noise": ("baxter", {"noise_std": 0.0, "velocity_noise_std": 0.0, "encoder_bits": 0}),
    "no friction drift": ("baxter", {"friction_drift_std": 0.0}),
    "no start transient": ("baxter", {"reset_motion": False}),
    "no integral": ("baxter", {"integral_crossover_hz": 0.0}),
    "no gravity error": ("baxter", {"gravity_comp_error": 0.0, "payload_kg": 0.0}),
    "no stiction, backlash, hysteresis": (
        "baxter",
        {
            "friction_model": "smooth",
            "gear_backlash": (0.0,) * 7,
            "spring_hysteresis_torque": (0.0,) * 7,
        },
    ),
    "gravity from the command": ("baxter", {"gravity_comp_input": "command"}),
}


@dataclass(frozen=True)
class Setup:
    trajectories: int = 80  # per variant: 1/5 random, 3/5 sinusoid, 1/5 segments
    seed: int = 11  # plant seed (its own robot id's otherwise)
    brnn_iterations: int = 0  # 0: no BRNN column (it costs minutes per variant)
    ilc_iterations: int = 8


class Bench:
    """One plant variant in this process: open-loop runs and the closed-loop law."""

    def __init__(self, config: EmulatorConfig, arm: ArmDescription) -> None:
        self.sim, self.arm = SeaArm(config, arm), arm

    def open_loop(self, u: np.ndarray) -> np.ndarray:
        self.sim.reset(u[0])
        return self.sim.run(self.clamp(u))[0]

    def closed_loop(self, q_d: np.ndarray, q_f: np.ndarray) -> np.ndarray:
        self.sim.reset(q_d[0])
        step = lambda q_c: self.sim.tick(self.clamp(q_c))[0]  # noqa: E731
        return track(step, q_d, self.clamp(q_f), GAIN, initial=self.sim.true_state[0]).actual

    def clamp(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.arm.lower, self.arm.upper)


def collect(bench: Bench, root: Path, n: int) -> Dataset:
    shutil.rmtree(root, ignore_errors=True)  # a variant's data is remade every run
    spec = tj.TrainingSetSpec(n // 5, n - 2 * (n // 5), seed=7, n_segments=n // 5)
    items = spec.items()
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items]
    gen = {"params": asdict(spec.params), "ablation": True}
    ds = Dataset.open_or_create(root, RobotRecord.from_arm(bench.arm), 100.0, gen, records)
    for item in items:
        q_d = tj.generate(item, bench.arm, spec.params)
        ds.write(item.id, q_d, bench.open_loop(q_d))
    return ds


def study_row(bench: Bench, q_d: np.ndarray, filters: dict, setup: Setup) -> dict:
    first, again = bench.closed_loop(q_d, q_d), bench.closed_loop(q_d, q_d)
    base = tracking_error(first, q_d)

    def reduction(actual: np.ndarray) -> float:
        return mean_improvement(base, tracking_error(actual, q_d))

    row = {"baseline_l2": base.mean_l2}
    row["floor"] = mean_improvement(base, noise_floor(first, again))
    for name, model in filters.items():
        row[name] = reduction(bench.closed_loop(q_d, brnn_filter(model, q_d)))
    ilc = robot_ilc(
        bench.open_loop, q_d, clamp=bench.clamp, config=RobotIlcConfig(setup.ilc_iterations)
    )
    row["ilc"] = reduction(bench.closed_loop(q_d, ilc.input))
    return row


def variant(name: str, setup: Setup, work: Path, arm: ArmDescription) -> dict:
    plant, overrides = VARIANTS[name]
    bench = Bench(plant_config(plant, seed=setup.seed, **overrides), arm)
    t0 = time.monotonic()
    ds = collect(bench, work / name.replace(" ", "_").replace(",", ""), setup.trajectories)
    filters = {
        "linear_no_memory": fit_linear(ds, memory_s=())[0],
        "linear": fit_linear(ds)[0],
    }
    if setup.brnn_iterations:
        cfg = replace(ModelConfig.default("inverse"), rate_hz=100.0)
        tc = TrainConfig(iterations=setup.brnn_iterations)
        filters["brnn"] = train(ds, cfg, tc, progress=False).model
    out = {"studies": {}}
    for study in STUDY_NAMES:
        q_d = STUDIES.get_or_fail(study).desired(arm)
        out["studies"][study] = study_row(bench, q_d, filters, setup)
    out["seconds"] = time.monotonic() - t0
    bench.sim.close()
    return out


def markdown(results: dict) -> str:
    cols = ["floor", "linear_no_memory", "linear", "brnn", "ilc"]
    head = "| plant | " + " | ".join(f"{s}: " + " / ".join(cols) for s in STUDY_NAMES) + " |"
    lines = [head, "|---|" + "---|" * len(STUDY_NAMES)]
    for name, res in results.items():
        cells = []
        for s in STUDY_NAMES:
            row = res["studies"][s]
            cells.append(" / ".join(f"{row[c]:.1f}" if c in row else "-" for c in cols))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.ablation", description=__doc__)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--trajectories", type=int, default=Setup.trajectories)
    p.add_argument("--brnn-iterations", type=int, default=0)
    p.add_argument("--work", type=Path, default=Path("runs/ablation"))
    p.add_argument("--json", type=Path, help="write the results here too")
    args = p.parse_args(argv)
    setup = Setup(trajectories=args.trajectories, brnn_iterations=args.brnn_iterations)
    arm, results = load_arm(), {}
    for name in args.variants:
        results[name] = variant(name, setup, args.work, arm)
        print(f"{name}: {json.dumps(results[name]['studies'])}", file=sys.stderr, flush=True)
        if args.json:  # after every variant: a long run loses nothing when stopped
            args.json.write_text(json.dumps({"setup": asdict(setup), "results": results}, indent=2))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
