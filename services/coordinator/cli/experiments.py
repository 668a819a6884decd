"""Experiment commands: coupling (Fig. 2), the tracking studies, `track` and `report`.

flextrack coupling                              # Fig. 2 + peak deviation per joint
flextrack study sinusoid                        # Table I + Fig. 7 data
flextrack track --trajectory my.csv --json      # any trajectory, every method
flextrack report --out runs/report              # all studies: tables.md/json + figures
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from services.coordinator.cli.output import JSON, console, print_json
from services.coordinator.clients.live import Live, live
from services.coordinator.context import CliContext
from services.coordinator.results import adaptation
from services.coordinator.results.live_teleop import SavedLive
from services.coordinator.results.report import gain_over_linear_line, study_table, write_report
from services.coordinator.results.study_store import load_study
from services.coordinator.runs.studies import fit_check
from services.coordinator.runs.studies import run_named_study as _run_study
from services.coordinator.runs.teleop import live_teleop
from services.coordinator.runs.training import model_kinds
from services.coordinator.science import trajectories
from services.coordinator.science.coupling import coupling_trajectory, peak_deviation, plot_coupling
from services.coordinator.science.experiments import (
    ExperimentConfig,
    StudyResult,
    run_study,
)
from services.coordinator.science.methods import (
    REGISTRY,
    lockstep_methods,
    method_title,
    register_model_kinds,
)
from services.coordinator.science.studies import STUDIES, services_for
from shared.realtime import realtime_section
from shared.robot_description import load_arm

commands = typer.Typer()


def models_dir(ctx: CliContext, override: Path | None = None) -> Path:
    return (override or ctx.paths.models).resolve()


def use_models(env: Live, directory: Path) -> dict:
    """Point the inference service at `directory` and say which checkpoints it loaded."""
    info = env.inference.reload(str(directory))
    register_model_kinds(info.kinds)  # every inverse kind it has is a method of the studies
    if not info.models:
        raise typer.BadParameter(
            f"no trained models in {directory}: run `flextrack train` or `flextrack demo`"
        )
    for name, m in info.models.items():
        console.print(
            f"model [bold]{name}[/]: {m.get('path')} ({m.get('params')} parameters, "
            f"hidden {m.get('hidden')}, {m.get('iterations')} iterations, "
            f"test MSE {m.get('test_mse', 0):.3g} rad^2)"
        )
    return {"models_dir": str(directory), "models": info.models}


@contextmanager
def live_with_models(
    ctx: CliContext, needed: list[str], override: Path | None = None, required: bool = True
) -> Iterator[tuple[Live, dict]]:
    """Live services with the inference service pointed at the model directory; yields the
    services and the provenance of the checkpoints it loaded. `required=False` (no chosen
    method is learned): the models, if any, are left alone, and the provenance is empty."""
    directory = models_dir(ctx, override)
    with live(ctx, needed, models_dir=directory) as env:
        yield env, use_models(env, directory) if required else {}


def known_study(name: str) -> str:
    if name not in STUDIES:
        raise typer.BadParameter(f"unknown study {name!r}; choose from {', '.join(STUDIES)}")
    return name


def print_study(study: StudyResult) -> None:
    table = study_table(study)
    t = Table(title=study.title)
    t.add_column("joint" if study.units == "rad" else "axis")
    for m in table["methods"]:
        t.add_column(f"{method_title(m)}\nl2 / l-inf ({study.units})", justify="right")
    for i, axis in enumerate(study.axes):
        t.add_row(
            axis, *(f"{e['l2'][i]:.4f} / {e['linf'][i]:.4f}" for e in table["methods"].values())
        )
    if "baseline" in table["methods"]:
        t.add_row(
            "mean l2 gain",
            *(f"{e['mean_improvement_pct']:+.1f} %" for e in table["methods"].values()),
        )
    console.print(t)
    gain = gain_over_linear_line(table)
    if gain:
        console.print(gain)


def one_line(text: str) -> None:
    """A line on stderr as is: never wrapped at the terminal's width, no markup."""
    console.print(text, highlight=False, soft_wrap=True, markup=False)


def run_named_study(ctx: CliContext, env: Live, name: str, *args, **kwargs) -> StudyResult:
    """runs/studies.py's run, its lines on the terminal (an unknown name: a usage error)."""
    known_study(name)
    return _run_study(ctx, env, name, *args, log=console.print, **kwargs)


def _config(gain: float, methods: str, robot_ilc: int, limit: int) -> ExperimentConfig:
    """The study settings; `methods` "" is every lockstep method (`_every_method` adds the
    inference service's other model kinds once it has answered)."""
    asked = tuple(m.strip() for m in methods.split(",")) if methods else ()
    if any(m not in REGISTRY for m in asked):  # another model kind's method? (its registry)
        register_model_kinds(model_kinds())
    known = lockstep_methods()
    chosen = asked or known
    unknown = {m for m in chosen if m not in REGISTRY or REGISTRY[m].feedforward is None}
    if unknown:
        raise typer.BadParameter(f"unknown methods {sorted(unknown)}; known: {', '.join(known)}")
    return ExperimentConfig(
        gain=gain, methods=chosen, robot_ilc_iterations=robot_ilc, limit_iterations=limit
    )


def _every_method(cfg: ExperimentConfig, methods: str) -> ExperimentConfig:
    """With no --methods: every lockstep method, the connected inference service's other model
    kinds' included (registered by `use_models`)."""
    return cfg if methods else replace(cfg, methods=lockstep_methods())


GAIN = typer.Option(
    ExperimentConfig.gain, "--gain", "-k", help="feedback gain k (default chosen by measurement)"
)
METHODS_OPT = typer.Option(
    "", "--methods", help=f"comma list of {', '.join(lockstep_methods())} (default all)"
)
ROBOT_ILC = typer.Option(
    ExperimentConfig.robot_ilc_iterations, help="extra robot ILC iterations after a learned q_f"
)
LIMIT = typer.Option(
    ExperimentConfig.limit_iterations, help="robot ILC iterations for the limit column"
)
MODELS = typer.Option(
    None, "--models", help="model directory (default: WORKDIR/models, what train/demo wrote)"
)


def adaptation_sections(workdir: Path, models: Path) -> list[str]:
    """The report's adaptation sections: the study (WORKDIR/adaptation/summary.json, from
    analysis/adaptation.py --json) and the adapted sets beside the models."""
    study = workdir / "adaptation" / "summary.json"
    sections = []
    if study.is_file():
        sections.append(adaptation.study_markdown(json.loads(study.read_text())))
    sections.append(adaptation.adapted_sets_markdown(adaptation.adapted_sets(models)))
    return sections


def run_coupling(env: Live, path: Path) -> np.ndarray:
    """Fig. 2 on a live robot; returns each joint's peak deviation (rad)."""
    arm = load_arm()
    q_d = coupling_trajectory(arm)
    resp = env.robot.run_trajectory(q_d, start=q_d[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    plot_coupling(resp.position, q_d, arm, path)
    deviation = peak_deviation(resp.position, q_d)
    t = Table(title="Peak deviation from rest with only left_e1 commanded to move")
    t.add_column("joint")
    t.add_column("commanded", justify="center")
    t.add_column("peak deviation (rad)", justify="right")
    moving = np.ptp(q_d, axis=0) > 0
    for name, dev, moves in zip(arm.joint_names, deviation, moving, strict=True):
        t.add_row(name, "moves" if moves else "fixed", f"{dev:.4f}")
    console.print(t)
    console.print(f"figure: {path}")
    return deviation


@commands.command()
def coupling(ctx: typer.Context, out: Path = typer.Option(None, help="figure path (PNG)")) -> None:
    """Fig. 2: command only joint 4 (left_e1); every other joint held. Prints peak deviations."""
    with live(ctx.obj, ["robot_emulator"]) as env:
        run_coupling(env, out or ctx.obj.paths.figure("fig2_coupling.png"))


@commands.command()
def study(
    ctx: typer.Context,
    name: str = typer.Argument(..., help=f"one of {', '.join(STUDIES)}"),
    gain: float = GAIN,
    methods: str = METHODS_OPT,
    robot_ilc: int = ROBOT_ILC,
    limit: int = LIMIT,
    models: Path = MODELS,
    samples: int = typer.Option(2500, help="lockstep path samples (2500: the paper's)"),
    json_output: bool = JSON,
) -> None:
    """Run one of the paper's studies through live services and save it for `report`."""
    known_study(name)
    cfg = _config(gain, methods, robot_ilc, limit)
    with live_with_models(ctx.obj, services_for([name]), models) as (env, provenance):
        cfg = _every_method(cfg, methods)
        result = run_named_study(ctx.obj, env, name, cfg, provenance, samples)
    print_json(study_table(result)) if json_output else print_study(result)


@commands.command()
def track(
    ctx: typer.Context,
    trajectory: Path = typer.Option(
        ..., "--trajectory", "-t", exists=True, help=".npy (N x 7) or CSV with joint-name header"
    ),
    gain: float = GAIN,
    methods: str = METHODS_OPT,
    robot_ilc: int = ROBOT_ILC,
    limit: int = LIMIT,
    models: Path = MODELS,
    json_output: bool = JSON,
) -> None:
    """Run any joint trajectory through every method and print the paper's table."""
    arm = load_arm()
    q_d = trajectories.load_trajectory(trajectory, arm)
    cfg = _config(gain, methods, robot_ilc, limit)
    learned = any(REGISTRY[m].needs_models for m in cfg.methods)  # only "baseline": no models
    with live_with_models(ctx.obj, services_for([]), models, learned) as (env, provenance):
        cfg = _every_method(cfg, methods)
        result = run_study(
            trajectory.stem,
            f"Trajectory {trajectory.name}",
            q_d,
            env.robot,
            env.inference,
            arm,
            cfg,
            log=console.print,
        )
        fit_check(ctx.obj, env, result, f"track {trajectory.name}", one_line)
    result.provenance.update(provenance, trajectory=str(trajectory))
    print_json(study_table(result)) if json_output else print_study(result)


@commands.command()
def report(
    ctx: typer.Context,
    out: Path = typer.Option(None, help="report directory (default WORKDIR/report)"),
    studies: str = typer.Option(",".join(STUDIES), help="comma list of studies to include"),
    rerun: bool = typer.Option(False, help="run every study again instead of reusing saved ones"),
    gain: float = GAIN,
    robot_ilc: int = ROBOT_ILC,
    limit: int = LIMIT,
    models: Path = MODELS,
) -> None:
    """All studies in one report: tables.md, tables.json, figures; prints the tables."""
    names = [known_study(s.strip()) for s in studies.split(",") if s.strip()]
    paths = ctx.obj.paths
    out = out or paths.report
    done = {n: None if rerun else load_study(paths.studies, n) for n in names}
    if any(m not in REGISTRY for s in done.values() if s is not None for m in s.runs):
        register_model_kinds(model_kinds())  # the titles and colours of another kind's method
    missing = [n for n, s in done.items() if s is None]
    if missing:
        cfg = _config(gain, "", robot_ilc, limit)
        with live_with_models(ctx.obj, services_for(missing), models) as (env, provenance):
            cfg = _every_method(cfg, "")
            for n in missing:
                done[n] = run_named_study(ctx.obj, env, n, cfg, provenance)
    results = [done[n] for n in names]
    figures = {
        "Fig. 2: joint coupling": "fig2_coupling.png",
        "Fig. 5: manipulability": "fig5_manipulability.png",
    }
    doc = write_report(
        results,
        out,
        load_arm(),
        {"workdir": str(ctx.obj.workdir), "studies": names},
        figures,
        relative=paths.relative,
        sections=adaptation_sections(paths.root, models_dir(ctx.obj, models)),
    )
    for s in results:
        print_study(s)
    figures = ", ".join(sorted(doc["figures"].values()))
    console.print(f"report: {out / 'tables.md'}, {out / 'tables.json'}, figures: {figures}")


@commands.command()
def teleop(
    ctx: typer.Context,
    script: Path = typer.Option(
        None, "--script", exists=True, help="headless: play this twist script (.json/.csv)"
    ),
    duration: float = typer.Option(
        60.0, help="live runs: at most this many s (Ctrl-C or quitting the input ends earlier)"
    ),
    compensate: bool = typer.Option(
        True, help="real-time BRNN compensation (--no-compensate: baseline)"
    ),
    baseline: bool = typer.Option(
        True,
        help="live runs: afterwards replay the recorded q_d without compensation (as long "
        "again; Ctrl-C skips) for the same table and figure as the scripted study",
    ),
    gain: float = GAIN,
    models: Path = MODELS,
) -> None:
    """Teleoperation with real-time BRNN compensation (paper Table IV, Fig. 9).

    With --script: the headless study (baseline vs BRNN on a scripted session). Without:
    you drive the arm and this records. In another terminal run
    `python -m services.teleop --keyboard` (or --gamepad, which needs the \\[gamepad] extra:
    pip install -e '.\\[gamepad]'); it drives the teleop service this command uses or starts.
    The run ends after --duration, on Ctrl-C, or when the input or the teleop service
    stops, and always keeps what was recorded: WORKDIR/teleop/live-<time>.npz with the
    figure (.png) and table (.md, .json) next to it. WORKDIR is --workdir (or
    FLEXTRACK_WORKDIR; default ./runs), as for every command. To record every Zenoh
    stream too: flextrack --record run.mcap teleop.
    """
    services = _teleop_services(ctx.obj, models)
    if script is not None:
        with services as (env, provenance):
            result = run_named_study(
                ctx.obj, env, "teleop", _config(gain, "", 0, 0), provenance, teleop_script=script
            )
            print_study(result)
        return
    saved = live_teleop(ctx.obj, services, duration, compensate, baseline, gain, log=_say)
    if saved is not None:
        print_saved_live(saved)


@contextmanager
def _teleop_services(ctx: CliContext, models: Path | None) -> Iterator[tuple[Live, dict]]:
    """The teleop study's live services, entered at the relay's SCHED_FIFO priority (before
    the session: its threads inherit it), and the provenance of the models loaded."""
    with (
        realtime_section(ctx.rt_priority),
        live_with_models(ctx, services_for(["teleop"]), models) as pair,
    ):
        yield pair


def _say(text: str) -> None:
    """One line of the live run, never wrapped at the terminal's width (a log keeps it)."""
    console.print(text, soft_wrap=True)


def print_saved_live(saved: SavedLive) -> None:
    """The whole drive's table, the comparison's (when replays ran), and where it all is."""
    print_study(saved.whole)
    if saved.compared is not saved.whole:
        print_study(saved.compared)
    console.print(saved.coverage)
    console.print(saved.line)
