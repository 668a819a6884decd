"""`flextrack adapt`'s run: the nominal models adapted with new runs of the changed arm, and
scored on paths the adaptation never saw. No Zenoh in here (the robot and inference clients
are passed in).

    jobs = adapt_jobs(nominal_dir, dataset, out_dir, kinds)       # one child per model
    for job in jobs: run_training_job(job)                       # runs/training.py
    scores = score_models(robot, inference, {"nominal": d0, "adapted": d1}, paths, reload)

The adapting itself runs in the inference service's process family
(`python -m services.inference.adapt`, services/inference/adapt.py), as training does: the
coordinator never imports it. The nominal directory is only read.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from services.coordinator.orchestration.compose_file import REPO_ROOT
from services.coordinator.runs.training import TrainingFailed, child_env
from services.coordinator.science.adaptation import mean_over_paths, recovery
from services.coordinator.science.experiments import ExperimentConfig, run_study
from services.coordinator.science.metrics import mean_improvement
from services.coordinator.science.studies import STUDIES
from shared.dataset import atomic_write
from shared.robot_description import ArmDescription

ADAPTED = "adapted"  # <models>/adapted/<name>/: the adapted models, beside the nominal ones
CHECK_PATHS = ("sinusoid", "random", "cartesian")  # the studies' paths: in no training set


@dataclass(frozen=True)
class AdaptJob:
    """One `python -m services.inference.adapt` child (run like a TrainingJob)."""

    kind: str
    nominal: Path
    dataset: Path
    out: Path
    iterations: int = 800

    def argv(self) -> list[str]:
        return [
            sys.executable, "-m", "services.inference.adapt", str(self.nominal.resolve()),
            "--dataset", str(self.dataset.resolve()), "--out", str(self.out.resolve()),
            "--iterations", str(self.iterations),
        ]  # fmt: skip


def adapt_jobs(
    nominal_dir: Path, dataset: Path, out_dir: Path, kinds: list[str], iterations: int | None = None
) -> list:
    """A job per kind with a nominal checkpoint; `FileNotFoundError` when none has."""
    steps = {} if iterations is None else {"iterations": iterations}
    jobs = [
        AdaptJob(k, nominal_dir / f"{k}.pt", dataset, out_dir / f"{k}.pt", **steps)
        for k in kinds
        if (nominal_dir / f"{k}.pt").is_file()
    ]
    if not jobs:
        raise FileNotFoundError(f"no checkpoint of {', '.join(kinds)} in {nominal_dir}")
    return jobs


def run_adapt_job(job: AdaptJob, console=None, timeout_s: float = 1800.0) -> dict:
    """Run one child; its JSON result. Raises TrainingFailed (one line) when it fails."""
    if console is not None:
        console.print(f"adapting {job.kind} ({job.nominal.name}) on {job.dataset} ...")
    proc = subprocess.run(
        [*job.argv(), "--json"], cwd=REPO_ROOT, env=child_env(), capture_output=True,
        text=True, timeout=timeout_s,
    )  # fmt: skip
    lines = proc.stdout.strip().splitlines()
    if proc.returncode or not lines:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise TrainingFailed(f"adapting {job.kind} failed (exit {proc.returncode}): {last}", 1)
    result = json.loads(lines[-1])
    if console is not None:
        console.print(
            f"adapted {job.kind}: {result['method']} ({result['setting']}) on {result['runs']} "
            f"runs in {result['seconds']:.1f} s; held-out MSE {result['nominal_holdout_mse']:.3e}"
            f" -> {result['holdout_mse']:.3e} rad²; saved {result['checkpoint']}"
        )
    return result


def run_adapt_jobs(jobs: list[AdaptJob], console=None, workers: int = 2) -> list[dict]:
    """Every job, `workers` children at a time (each runs one torch thread: on a 2-core host
    the BRNN's fine-tuning and the other kinds' share the wall time); results in job order.
    The first failure is raised (TrainingFailed) once the children already running end."""
    pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="adapt")
    try:
        futures = [pool.submit(run_adapt_job, job, console) for job in jobs]
        return [f.result() for f in futures]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # a failure starts no further child


def score_models(
    robot,
    inference,
    model_dirs: Mapping[str, Path],
    kind_methods: Mapping[str, str],
    paths: list[str],
    reload: Callable[[Path], dict],
    arm: ArmDescription,
    gain: float,
    log: Callable[[str], None] = lambda _m: None,
    samples: int = 2500,
) -> dict:
    """Per model set (name -> directory), method and path: the mean l2 reduction (%) of the
    law with that feedforward. `kind_methods`: each inverse model kind's study method (the
    inference service's kind registry, runs.training.model_kinds). `reload(dir)` points the
    inference service at a directory and returns the models it loaded (the CLI's
    `use_models`)."""
    out: dict = {}
    for name, directory in model_dirs.items():
        loaded = reload(directory)
        methods = tuple(m for k, m in kind_methods.items() if k in loaded.get("models", {}))
        cfg = ExperimentConfig(gain=gain, methods=("baseline", *methods), noise_floor=False)
        out[name] = {m: {} for m in methods}
        for path in paths:
            spec = STUDIES.get_or_fail(path)
            study = run_study(
                path, spec.title, spec.desired(arm, samples), robot, inference, arm, cfg,
                cartesian=spec.cartesian, log=log,
            )  # fmt: skip
            base = study.runs["baseline"].error
            for m in methods:
                out[name][m][path] = mean_improvement(base, study.runs[m].error)
    return out


def summary(
    scores: dict, runs: int, compute_s: float, reference: str | None, learned: set[str]
) -> dict:
    """The one-run result: per model set and method the mean reduction, and (with a
    reference set) the recovery of the best adapted method of `learned` (the methods of
    learned kinds; else of any)."""
    means = {s: {m: mean_over_paths(p) for m, p in ms.items()} for s, ms in scores.items()}
    out = {"runs": runs, "compute_s": round(compute_s, 1), "reduction": scores, "mean": means}
    adapted = list(means.get(ADAPTED, {}))
    candidates = [m for m in adapted if m in learned] or adapted
    if reference and candidates:
        best = max(candidates, key=lambda m: means[ADAPTED][m])
        back = recovery(means["nominal"][best], means[ADAPTED][best], means[reference][best])
        out |= {"model": best, "recovery_pct": back.recovery_pct,
                "gap_closed_pct": back.gap_closed_pct, "reference": reference}  # fmt: skip
    else:
        out |= {"recovery_pct": None, "gap_closed_pct": None, "reference": None}
    return out


def save_summary(out_dir: Path, result: dict, provenance: dict) -> Path:
    """`<out_dir>/adapt.json`: what was adapted from what, and how it scored (atomic)."""
    path = out_dir / "adapt.json"
    doc = {"created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **provenance, **result}
    text = json.dumps(doc, indent=2, default=float).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(text))
    return path
