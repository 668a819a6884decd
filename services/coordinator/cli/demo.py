"""`flextrack demo`: the whole pipeline, end to end, against live services.

    flextrack demo            # reduced scale, < 20 min on 2 cores
    flextrack demo --full     # paper scale: 500 + 100 segments trajectories, 10000 iterations
    flextrack demo --fresh    # redo every step instead of reusing what is on disk

Steps: start (or reuse) the services; Fig. 2 coupling test; collect the training set on every
emulator; fit the linear FIR baseline; train the forward GRU and the bidirectional GRU side by
side (one torch thread each); load them into the inference
service; run the four studies; Fig. 5; write the report. Each step's output lands in
WORKDIR and is reused on a re-run (the dataset resumes, trained checkpoints and finished
studies are kept unless --fresh).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import typer

from services.coordinator.cli.data import (
    collect_cmd,
    default_dataset,
    run_training,
)
from services.coordinator.cli.experiments import (
    print_study,
    run_coupling,
    run_named_study,
    use_models,
)
from services.coordinator.cli.output import console
from services.coordinator.clients.live import live
from services.coordinator.results.report import write_report
from services.coordinator.results.study_store import load_study
from services.coordinator.runs.training import TrainingJob, model_kinds, train_concurrently
from services.coordinator.science.experiments import ExperimentConfig
from services.coordinator.science.manipulability import plot_manipulability
from services.coordinator.science.methods import register_model_kinds
from services.coordinator.science.studies import STUDIES
from shared.dataset import Dataset, atomic_write
from shared.robot_description import load_arm

commands = typer.Typer()


@dataclass(frozen=True)
class Scale:
    n_random: int
    n_sinusoid: int
    length: int
    forward_iterations: int
    inverse_iterations: int
    n_segments: int = 0  # holds, ramps, reversals, corners (issue 23; not in the paper's set)


QUICK = Scale(
    n_random=12, n_sinusoid=48, length=2500, forward_iterations=1500, inverse_iterations=1500,
    n_segments=12,
)  # fmt: skip
FULL = Scale(
    n_random=100, n_sinusoid=400, length=2500, forward_iterations=10000, inverse_iterations=10000,
    n_segments=100,
)  # fmt: skip


def _step(title: str) -> float:
    console.rule(f"[bold]{title}")
    return time.perf_counter()


def _trained(
    state_file: Path, kind: str, dataset_fp: str, iterations: int, checkpoint: Path
) -> bool:
    if not checkpoint.exists() or not state_file.exists():
        return False
    state = json.loads(state_file.read_text()).get(kind, {})
    return state.get("dataset") == dataset_fp and state.get("iterations") == iterations


def _mark_trained(state_file: Path, kind: str, dataset_fp: str, iterations: int) -> None:
    state = json.loads(state_file.read_text()) if state_file.exists() else {}
    state[kind] = {"dataset": dataset_fp, "iterations": iterations, "finished": time.time()}
    text = json.dumps(state, indent=1).encode()
    atomic_write(state_file, lambda f: f.write(text))


@commands.command()
def demo(
    ctx: typer.Context,
    full: bool = typer.Option(False, "--full", help="paper scale (500 + 100, 10000 iterations)"),
    fresh: bool = typer.Option(False, "--fresh", help="redo every step, reuse nothing"),
    emulators: int = typer.Option(2, help="emulator instances to start for data collection"),
    gain: float = typer.Option(ExperimentConfig.gain, "--gain", "-k", help="feedback gain k"),
    n_random: int = typer.Option(None, "--random", help="override: random training trajectories"),
    n_sinusoid: int = typer.Option(
        None, "--sinusoid", help="override: sinusoid training trajectories"
    ),
    n_segments: int = typer.Option(
        None, "--segments", help="override: holds/ramps/corners training trajectories"
    ),
    length: int = typer.Option(None, "--length", help="override: samples per training trajectory"),
    iterations: int = typer.Option(
        None, "--iterations", help="override: training iterations per model"
    ),
    study_samples: int = typer.Option(
        2500, help="samples of the sinusoid/random/Cartesian test paths"
    ),
    teleop_script: Path = typer.Option(
        None, help="teleop input script (default: the shipped random user)"
    ),
    robot_ilc: int = typer.Option(
        ExperimentConfig.robot_ilc_iterations, help="extra robot ILC iterations"
    ),
    limit: int = typer.Option(
        ExperimentConfig.limit_iterations, help="robot ILC iterations for the limit"
    ),
) -> None:
    """Start services, collect, train both models, run all four studies, write the report."""
    c, paths, scale_name = ctx.obj, ctx.obj.paths, "paper" if full else "reduced"
    scale = _scale(FULL if full else QUICK, n_random, n_sinusoid, length, iterations, n_segments)
    dataset_dir, models = _prepare(c, fresh)
    t_start = time.perf_counter()
    console.print(f"flextrack demo ({scale_name} scale): {scale}; workdir {c.workdir}")
    register_model_kinds(model_kinds())  # every inverse kind is a method of the studies
    cfg = ExperimentConfig(gain=gain, robot_ilc_iterations=robot_ilc, limit_iterations=limit)
    services = ["robot_emulator", "inference", "teleop"]
    with live(c, services, emulators=emulators, models_dir=models) as env:
        _step("1/7 coupling test (Fig. 2)")
        run_coupling(env, paths.report / "fig2_coupling.png")
        # Release our command lease: collect commands every emulator through its own clients,
        # and the robot grants one commander at a time (the studies take the lease back).
        env.robot.close()
        dataset_fp = _collect(ctx, dataset_dir, scale, emulators)
        _train_models(c, dataset_dir, dataset_fp, scale)
        t = _step("6/7 tracking studies")
        provenance = use_models(env, models) | {
            "dataset": str(dataset_dir),
            "dataset_fingerprint": dataset_fp,
            "plant": env.robot.info().parameters.get("plant", "unknown"),
        }
        results = _studies(c, env, cfg, provenance, study_samples, teleop_script)
        console.print(f"studies: {time.perf_counter() - t:.0f} s")
    _report(c, dataset_dir, results, provenance | {"scale": scale_name, "gain": gain})
    minutes = (time.perf_counter() - t_start) / 60
    console.print(f"demo finished in {minutes:.1f} min; report: {paths.report / 'tables.md'}")


def _scale(base: Scale, n_random, n_sinusoid, length, iterations, n_segments=None) -> Scale:
    """The base scale with the command line's overrides (None: keep the base's)."""
    return Scale(
        n_segments=base.n_segments if n_segments is None else n_segments,
        n_random=base.n_random if n_random is None else n_random,
        n_sinusoid=base.n_sinusoid if n_sinusoid is None else n_sinusoid,
        length=base.length if length is None else length,
        forward_iterations=base.forward_iterations if iterations is None else iterations,
        inverse_iterations=base.inverse_iterations if iterations is None else iterations,
    )


def _prepare(c, fresh: bool) -> tuple[Path, Path]:
    """The dataset and models directories (created); --fresh empties every step's output."""
    paths = c.paths
    if fresh:
        for sub in (paths.train_dataset.parent, paths.models, paths.studies, paths.report):
            shutil.rmtree(sub, ignore_errors=True)
    models = paths.models.resolve()
    models.mkdir(parents=True, exist_ok=True)
    paths.report.mkdir(parents=True, exist_ok=True)
    return default_dataset(c), models


def _collect(ctx: typer.Context, dataset_dir: Path, scale: Scale, emulators: int) -> str:
    """Step 2: collect (or resume) the training set; its fingerprint."""
    counts = (
        f"{scale.n_random} random + {scale.n_sinusoid} sinusoid + {scale.n_segments} segments"
        f" x {scale.length}"
    )
    t = _step(f"2/7 data collection: {counts}")
    collect_cmd(
        ctx,
        dataset=dataset_dir,
        n_random=scale.n_random,
        n_sinusoid=scale.n_sinusoid,
        n_segments=scale.n_segments,
        length=scale.length,
        seed=0,
        emulators=emulators,
    )
    dataset_fp = Dataset.open(dataset_dir).fingerprint()
    console.print(
        f"collection step: {time.perf_counter() - t:.0f} s; dataset fingerprint {dataset_fp}"
    )
    return dataset_fp


def _train_models(c, dataset_dir: Path, dataset_fp: str, scale: Scale) -> None:
    """Steps 3-5: every model kind of the inference service's registry: the closed-form ones
    (the linear FIR baseline: seconds) one after the other, then the gradient-trained ones
    (the two GRUs) side by side.

    Training uses one torch thread per model, so forward and inverse train at the same time on
    two cores in about the time of one (`runs/training.py`). Checkpoints already trained on this
    dataset with these iterations are reused.
    """
    paths, state_file = c.paths, c.paths.demo_state
    kinds = model_kinds()
    for kind in (k["name"] for k in kinds if k["trainer"] == "fit"):
        t = _step(f"3/7 fit {kind}")
        if not _reuse(state_file, kind, dataset_fp, 0, paths.checkpoint(kind)):
            run_training(c, kind, dataset=dataset_dir, out=paths.checkpoint(kind), iterations=0)
            _mark_trained(state_file, kind, dataset_fp, 0)
            console.print(f"fit {kind}: {time.perf_counter() - t:.1f} s")
    iterations = {"forward": scale.forward_iterations, "inverse": scale.inverse_iterations}
    wanted = {k["name"]: iterations[k["role"]] for k in kinds if k["trainer"] == "gradient"}
    jobs = [
        TrainingJob(kind, dataset_dir, paths.checkpoint(kind), iters)
        for kind, iters in wanted.items()
        if not _reuse(state_file, kind, dataset_fp, iters, paths.checkpoint(kind))
    ]
    if not jobs:
        return
    what = " and ".join(f"{j.kind} ({j.iterations} iterations)" for j in jobs)
    t = _step(f"4-5/7 train {what}" + (", side by side" if len(jobs) > 1 else ""))
    if len(jobs) == 1:
        job = jobs[0]
        run_training(c, job.kind, dataset=dataset_dir, out=job.out, iterations=job.iterations)
    else:
        logs = ", ".join(str(paths.logs / f"train-{j.kind}.log") for j in jobs)
        console.print(f"logs: {logs}")
        train_concurrently(jobs, paths.logs, console=console)
    for job in jobs:
        _mark_trained(state_file, job.kind, dataset_fp, job.iterations)
    console.print(f"training: {time.perf_counter() - t:.0f} s")


def _reuse(state_file: Path, kind: str, dataset_fp: str, iterations: int, checkpoint: Path) -> bool:
    if _trained(state_file, kind, dataset_fp, iterations, checkpoint):
        console.print(
            f"{checkpoint} is trained on this dataset already: reused (--fresh to retrain)"
        )
        return True
    return False


def _studies(c, env, cfg: ExperimentConfig, provenance: dict, samples: int, teleop_script) -> list:
    """Step 6: the four studies; a saved study on this dataset with every method is reused."""
    results, fingerprint = [], provenance["dataset_fingerprint"]
    for name in STUDIES:
        saved = load_study(c.paths.studies, name)
        complete = saved is not None and (name == "teleop" or set(cfg.methods) <= set(saved.runs))
        if complete and saved.provenance.get("dataset_fingerprint") == fingerprint:
            console.print(f"study {name}: reusing the saved run ({c.paths.studies / name}.json)")
            results.append(saved)
            continue
        console.rule(STUDIES[name].title)
        results.append(run_named_study(c, env, name, cfg, provenance, samples, teleop_script))
    return results


def _report(c, dataset_dir: Path, results: list, provenance: dict) -> None:
    """Step 7: Fig. 5 against the studies' own q_d, then the report."""
    _step("7/7 manipulability (Fig. 5) and report")
    report_dir = c.paths.report
    train = [d.q_d for d in Dataset.open(dataset_dir).load_arrays()]
    tests = {s.name: s.desired for s in results}
    stats = plot_manipulability(load_arm(), train, tests, report_dir / "fig5_manipulability.png")
    for name, share in stats.coverage.items():
        console.print(f"manipulability: {name} {100 * share:.0f} % inside the training band")
    figures = {
        "Fig. 2: joint coupling": "fig2_coupling.png",
        "Fig. 5: manipulability": "fig5_manipulability.png",
    }
    write_report(results, report_dir, load_arm(), provenance, figures, relative=c.paths.relative)
    for s in results:
        print_study(s)
