"""`flextrack adapt`: the nominal models adapted to a changed arm from a handful of new runs.

flextrack adapt                                 # 20 new runs of 25 s, adapt, score on 3 paths
flextrack --variant worn adapt --runs 10        # on an emulated worn gearbox
flextrack adapt --dataset runs/data/mine --check ""          # the runs you made, no scoring
flextrack adapt --reference runs/scratch/models --json       # recovery vs from-scratch models

The nominal models (WORKDIR/models or --models) are never written: the adapted ones go to
<models>/adapted/<name>/ with `adapt.json` (what they came from, how they scored). Use them
like any model directory: `flextrack study sinusoid --models <models>/adapted/<name>`,
`flextrack teleop --models ...` (the stream serves the adapted BRNN), `flextrack up --models`.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.table import Table

from services.coordinator.cli.data import collect_set
from services.coordinator.cli.experiments import GAIN, MODELS, live_with_models, use_models
from services.coordinator.cli.experiments import models_dir as resolve_models
from services.coordinator.cli.output import JSON, console, print_json
from services.coordinator.runs.adaptation import (
    ADAPTED,
    CHECK_PATHS,
    adapt_jobs,
    run_adapt_jobs,
    save_summary,
    score_models,
    summary,
)
from services.coordinator.runs.training import model_kinds
from services.coordinator.science.studies import services_for
from shared.robot_description import load_arm

commands = typer.Typer()


@commands.command("adapt")
def adapt_cmd(
    ctx: typer.Context,
    runs: int = typer.Option(20, "--runs", min=2, max=200, help="new runs to collect"),
    length: int = typer.Option(2500, "--length", min=500, max=2500, help="setpoints a run"),
    seed: int = typer.Option(1, "--seed", help="their set seed (the training set's is 0)"),
    dataset: Path = typer.Option(None, "--dataset", help="use these runs, collect none"),
    models: Path = MODELS,
    name: str = typer.Option(None, "--name", help="adapted set's name (default: the robot id)"),
    check: str = typer.Option(",".join(CHECK_PATHS), help="paths to score on ('' for none)"),
    reference: Path = typer.Option(None, help="models trained from scratch on this arm"),
    gain: float = GAIN,
    samples: int = typer.Option(2500, min=600, max=2500, help="scored paths' samples"),
    iterations: int = typer.Option(None, min=0, help="fine-tuning steps at most (default 800)"),
    json_output: bool = JSON,
) -> None:
    """Adapt the models to this arm with a few new runs; score nominal against adapted."""
    c = ctx.obj
    nominal = resolve_models(c, models)
    set_name = name or c.robot
    out_dir = nominal / ADAPTED / set_name
    data_root = dataset or c.paths.root / "data" / f"adapt-{set_name}"
    if dataset is None:
        k = max(1, runs // 6)  # the training set's proportions: 1/6 random, 1/6 segments
        counts = {"n_random": k, "n_sinusoid": runs - 2 * k, "n_segments": k}
        collect_set(c, data_root, counts, length, seed, bar=not json_output)
    kinds = model_kinds()  # the inference service's registry: every kind, its study method
    try:
        jobs = adapt_jobs(nominal, data_root, out_dir, [k["name"] for k in kinds], iterations)
    except FileNotFoundError as e:
        raise typer.BadParameter(f"{e}: run `flextrack train` or `flextrack demo` first") from e
    started = time.monotonic()
    results = run_adapt_jobs(jobs, console if not json_output else None)
    wall_s = time.monotonic() - started  # the children run two at a time
    compute_s = sum(r["cpu_seconds"] for r in results)  # CPU: the compute, on a busy host too
    sets = {"nominal": nominal, ADAPTED: out_dir} | (
        {"scratch": reference.resolve()} if reference else {}
    )
    methods = {k["name"]: k["method"] for k in kinds if k["role"] == "inverse"}
    scores = _score(ctx, sets, methods, check, gain, samples) if check else {}
    learned = {k["method"] for k in kinds if k["learned"]}
    result = summary(scores, results[0]["runs"], compute_s, "scratch" if reference else None,
                     learned)  # fmt: skip
    provenance = {"nominal": str(nominal), "dataset": str(data_root), "models": results,
                  "wall_s": round(wall_s, 1)}  # fmt: skip
    saved = save_summary(out_dir, result, provenance)
    if json_output:
        print_json({"variants": {set_name: result}, "saved": str(saved)})
        return
    _print(result, set_name, saved)


def _score(ctx, sets: dict, methods: dict, check: str, gain: float, samples: int) -> dict:
    """Per model set, method and path: the reduction (runs.adaptation.score_models)."""
    paths = [p.strip() for p in check.split(",") if p.strip()]
    nominal = sets["nominal"]
    with live_with_models(ctx.obj, services_for([]), nominal) as (env, _):
        t0 = time.monotonic()
        scores = score_models(
            env.robot, env.inference, sets, methods, paths, lambda d: use_models(env, d),
            load_arm(), gain, log=console.print, samples=samples,
        )  # fmt: skip
        use_models(env, nominal)  # the service serves what it served before
    console.print(f"scored {len(sets)} model sets on {len(paths)} paths in "
                  f"{time.monotonic() - t0:.0f} s")  # fmt: skip
    return scores


def _print(result: dict, set_name: str, saved: Path) -> None:
    table = Table(title=f"adapted '{set_name}': mean l2 reduction on unseen paths (%)")
    table.add_column("models")
    methods = sorted({m for s in result["reduction"].values() for m in s})
    for m in methods:
        table.add_column(m, justify="right")
    for set_, by_method in result["mean"].items():
        table.add_row(set_, *(f"{by_method.get(m, float('nan')):.1f}" for m in methods))
    if result["reduction"]:
        console.print(table)
    line = f"{result['runs']} new runs, {result['compute_s']:.0f} CPU s of adapting"
    if result.get("recovery_pct") is not None:
        line += (f"; {result['model']} recovers {result['recovery_pct']:.0f} % of the "
                 f"from-scratch models' reduction ({result['gap_closed_pct']:.0f} % of the "
                 "lost ground)")  # fmt: skip
    console.print(f"{line}; saved {saved}")
