"""Data commands: collect the training set, train the models, plot manipulability (Fig. 5).

flextrack collect                   # 100 random + 400 sinusoids + 100 segments, every emulator
flextrack collect --emulators 2 --random 10 --sinusoid 40 --dataset runs/data/small
flextrack train forward                         # WORKDIR/models/forward.pt, progress bar
flextrack train inverse --iterations 2000 --hidden 16
flextrack train --list                          # the model kinds the inference service has
flextrack manipulability --out runs/report/fig5_manipulability.png

`collect` resumes: rerun the same command after Ctrl-C or a crash and only the missing
trajectories are played. `train` runs `python -m services.inference.train` as a child process
(the coordinator never imports the inference service; the kinds come from its registry,
`runs.training.model_kinds`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import typer
from rich.table import Table

from services.coordinator.cli.output import JSON, console, print_json
from services.coordinator.runs.collect import CollectReport, collect
from services.coordinator.runs.training import TrainingJob, model_kinds, run_training_job
from services.coordinator.science import trajectories as tj
from services.coordinator.science.manipulability import plot_manipulability
from shared.dataset import (
    Dataset,
    DatasetError,
    RobotRecord,
    TrajectoryRecord,
    ensure_free_space,
)
from shared.robot_description import load_arm
from shared.transport import ServiceWatcher

commands = typer.Typer()


def default_dataset(ctx_obj) -> Path:
    return ctx_obj.paths.train_dataset


def _announced(watcher: ServiceWatcher) -> Callable[[str], bool]:
    """Whether an emulator or a bridge still announces a robot id."""
    robot_services = ("robot_emulator", "rr_bridge")
    return lambda robot: any(
        s.robot == robot and s.service in robot_services for s in watcher.present()
    )


def _training_set(
    root: Path, arm, counts: dict[str, int], length: int, seed: int
) -> tuple[tj.TrainingSetSpec, Dataset]:
    """The set's spec and its dataset on disk (created, or opened to resume)."""
    try:
        params = tj.GeneratorParams(n_samples=length)
        spec = tj.TrainingSetSpec(**counts, seed=seed, params=params)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    generator = {"params": asdict(params), **counts, "set_seed": seed}
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in spec.items()]
    try:
        ds = Dataset.open_or_create(
            root, RobotRecord.from_arm(arm), params.rate_hz, generator, records
        )
    except DatasetError as e:
        raise typer.BadParameter(str(e)) from e
    return spec, ds


def _left_to_collect(ds: Dataset, length: int, joints: int) -> list[str]:
    """The ids still to collect, once every file on disk is checked (a damaged one is set
    aside, and said, to be collected again) and the disk has room for them (DiskFull)."""
    ds.clean_temporaries()
    for path, why in ds.set_aside_damaged():
        console.print(f"[yellow]dataset: {path} {why}: set aside (.damaged), collecting it again")
    todo = ds.missing()
    done = len(ds.items) - len(todo)
    console.print(f"dataset {ds.root}: {done}/{len(ds.items)} already collected")
    per_trajectory = length * (3 * joints + 1) * 8  # q_d, q, applied, flags
    ensure_free_space(ds.root, len(todo) * per_trajectory, f"collecting {len(todo)} trajectories")
    return todo


@commands.command("collect")
def collect_cmd(
    ctx: typer.Context,
    dataset: Path = typer.Option(None, "--dataset", help="dataset directory (WORKDIR/data/train)"),
    n_random: int = typer.Option(100, "--random", help="band-limited random trajectories"),
    n_sinusoid: int = typer.Option(400, "--sinusoid", help="multi-joint sinusoid trajectories"),
    n_segments: int = typer.Option(
        100, "--segments", help="holds, ramps, reversals and corners (not in the paper's set)"
    ),
    length: int = typer.Option(2500, "--length", help="setpoints per trajectory (100 Hz)"),
    seed: int = typer.Option(0, "--seed", help="set seed (trajectory i: seed*100000 + i)"),
    emulators: int = typer.Option(
        1, "--emulators", help="emulators to start if none run; every one found is used"
    ),
) -> None:
    """Play every trajectory open loop (q_c = q_d) and store (q_d, q); resumable."""
    root = dataset or default_dataset(ctx.obj)
    counts = {"n_random": n_random, "n_sinusoid": n_sinusoid, "n_segments": n_segments}
    collect_set(ctx.obj, root, counts, length, seed, emulators)


def collect_set(
    ctx_obj,
    root: Path,
    counts: dict[str, int],
    length: int,
    seed: int,
    emulators: int = 1,
    bar: bool = True,
) -> Dataset:
    """Collect the set's missing trajectories into `root` (resumes); the dataset. `bar`
    False: no progress bar (a command printing JSON on stdout)."""
    from services.coordinator.clients.live import connect_robots

    arm = load_arm()
    spec, ds = _training_set(root, arm, counts, length, seed)
    items, params = spec.items(), spec.params
    todo = _left_to_collect(ds, length, len(arm.joint_names))
    if not todo:
        return ds
    by_id = {i.id: i for i in items}
    with connect_robots(ctx_obj, min_count=emulators) as robots:
        console.print(f"collecting on {len(robots)} robot(s): {[r.robot for r in robots]}")
        # liveliness of every robot endpoint: a dead one is noticed in seconds (runs.collect)
        watcher = ServiceWatcher(robots[0].session)
        try:
            report = collect(
                ds, lambda tid: tj.generate(by_id[tid], arm, params), robots,
                progress=bar, alive=_announced(watcher),
            )  # fmt: skip
        finally:
            watcher.close()
    _print_collected(report)
    return ds


def _print_collected(report: CollectReport) -> None:
    """Every failed attempt, the counts, and the exit status (130 interrupted, 1 unfinished);
    a run the robots' faults stopped ends in one line saying why and what is kept."""
    if line := report.fault_line():
        console.print(line, soft_wrap=True)
        raise typer.Exit(130 if report.interrupted else 1)
    for name, why in report.faults.items():  # the other robots finished its work
        console.print(f"[yellow]retired[/] {name}: {why}", soft_wrap=True)
    for f in report.failures:
        console.print(f"[yellow]failed[/] {f.trajectory} on {f.endpoint}: {f.error}")
    console.print(
        f"wrote {len(report.written)} trajectories in {report.seconds:.1f} s "
        f"({report.per_minute:.1f}/min; per robot {report.per_endpoint}); "
        f"{report.remaining} remaining"
    )
    if report.interrupted:
        console.print("interrupted: rerun the same command to resume")
        raise typer.Exit(130)
    if report.remaining:
        raise typer.Exit(1)


@commands.command("train")
def train_cmd(
    ctx: typer.Context,
    kind: str = typer.Argument(
        None,
        help="a model kind: forward (GRU, for ILC), inverse (BiGRU filter), linear (FIR"
        " baseline), ... (--list)",
    ),
    list_kinds: bool = typer.Option(False, "--list", help="list the model kinds and exit"),
    dataset: Path = typer.Option(None, "--dataset", help="dataset directory (WORKDIR/data/train)"),
    out: Path = typer.Option(None, "--out", help="checkpoint (WORKDIR/models/<kind>.pt)"),
    iterations: int = typer.Option(10000, "--iterations", help="optimiser steps (paper 10000)"),
    hidden: int = typer.Option(None, "--hidden", help="GRU hidden units (default per kind)"),
    layers: int = typer.Option(None, "--layers", help="GRU layers (default 4 / 2)"),
    dropout: float = typer.Option(None, "--dropout", help="between layers (default 0.5 / 0)"),
    no_linear_skip: bool = typer.Option(
        False, "--no-linear-skip", help="the paper's plain GRU, without the FIR skip term"
    ),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(None, "--threads", help="torch CPU threads"),
    json_out: bool = JSON,
) -> None:
    """Train a model in a child process (progress bar with train and test MSE)."""
    if list_kinds or kind is None:
        _print_kinds(json_out)
        if kind is None and not list_kinds:
            raise typer.Exit(2)
        return
    run_training(
        ctx.obj,
        kind,
        dataset,
        out,
        iterations,
        hidden,
        layers,
        dropout,
        linear_skip=not no_linear_skip,
        seed=seed,
        threads=threads,
        json_out=json_out,
    )


def trainable() -> tuple[str, ...]:
    """The kinds `train` takes: every kind in the inference service's registry."""
    return tuple(k["name"] for k in model_kinds())


def _print_kinds(json_out: bool) -> None:
    kinds = model_kinds()
    if json_out:
        print_json(list(kinds))
        return
    t = Table(title="Model kinds (flextrack train KIND)")
    for col in ("kind", "role", "trainer", "streamed", "method", "what"):
        t.add_column(col)
    for k in kinds:
        row = (k["role"], k["trainer"], "yes" if k["streamable"] else "no", k["method"])
        t.add_row(k["name"], *row, k.get("summary", ""))
    console.print(t)


def run_training(
    ctx_obj,
    kind: str,
    dataset: Path | None = None,
    out: Path | None = None,
    iterations: int = 10000,
    hidden: int | None = None,
    layers: int | None = None,
    dropout: float | None = None,
    linear_skip: bool = True,
    seed: int = 0,
    threads: int | None = None,
    json_out: bool = False,
) -> None:
    """`python -m services.inference.train ...` as a child process; raises typer.Exit on failure."""
    known = trainable()
    if kind not in known:
        raise typer.BadParameter(f"kind must be one of {', '.join(known)}, got {kind!r}")
    job = TrainingJob(
        kind, dataset or default_dataset(ctx_obj), out or ctx_obj.paths.checkpoint(kind),
        iterations, hidden, layers, dropout, linear_skip, seed, threads,
    )  # fmt: skip
    # the child prints progress lines; the bar is drawn here (runs/progress.py)
    rc = run_training_job(job, json_out=json_out, console=console)
    if rc:
        raise typer.Exit(rc)


@commands.command("manipulability")
def manipulability_cmd(
    ctx: typer.Context,
    dataset: Path = typer.Option(
        None, "--dataset", help="use this dataset's q_d (default: regenerate the default set)"
    ),
    trajectory: list[Path] = typer.Option(
        None, "--trajectory", "-t", help="extra test trajectory file(s) (.npy / .csv)"
    ),
    out: Path = typer.Option(None, "--out", help="PNG (WORKDIR/report/fig5_manipulability.png)"),
    percentile: bool = typer.Option(
        False, "--percentile", help="5-95 percentile band, not min-max"
    ),
) -> None:
    """Fig. 5: manipulability of the training set (band) and the test trajectories (lines)."""
    arm = load_arm()
    if dataset is not None:
        ds = Dataset.open(dataset, expect_arm_fingerprint=arm.fingerprint())
        train = [d.q_d for d in ds.load_arrays()]
        if not train:
            raise typer.BadParameter(f"{dataset} has no collected trajectories yet")
    else:
        spec = tj.TrainingSetSpec()
        train = [tj.generate(i, arm, spec.params) for i in spec.items()]
    tests = {"sinusoid": tj.test_sinusoid(arm), "random": tj.test_random(arm)}
    for path in trajectory or []:
        tests[path.stem] = tj.load_trajectory(path, arm)
    target = out or ctx.obj.paths.figure("fig5_manipulability.png")
    stats = plot_manipulability(
        arm, train, tests, target, percentiles=(5.0, 95.0) if percentile else None
    )
    lo, hi = stats.train_range
    t = Table(title=f"Manipulability (training set range {lo:.4f} .. {hi:.4f})")
    for col in ("test trajectory", "min", "max", "inside the training band"):
        t.add_column(col, justify="right")
    for name, (t_lo, t_hi) in stats.test_range.items():
        t.add_row(name, f"{t_lo:.4f}", f"{t_hi:.4f}", f"{100 * stats.coverage[name]:.1f} %")
    console.print(t)
    console.print(f"figure: {target}")
