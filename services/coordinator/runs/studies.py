"""One named study as a run: played through the live services, fit-checked, saved under
WORKDIR/studies for `report` (a study stopped part-way is kept as <name>_partial). What
`flextrack study`, `report` and `demo` run; no Zenoh in here (the services are passed in)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from services.coordinator.clients.live import Live
from services.coordinator.context import CliContext
from services.coordinator.results.study_store import save_study
from services.coordinator.runs.fit_check import check_study
from services.coordinator.runs.teleop import run_teleop_study
from services.coordinator.science.experiments import (
    ExperimentConfig,
    StudyInterrupted,
    StudyResult,
    run_study,
)
from services.coordinator.science.studies import STUDIES
from shared.robot_description import load_arm

Log = Callable[[str], None]


def run_named_study(
    ctx: CliContext,
    env: Live,
    name: str,
    cfg: ExperimentConfig,
    provenance: dict,
    samples: int = 2500,
    teleop_script: Path | None = None,
    log: Log = print,
) -> StudyResult:
    """Run the study `name` (`ValueError` naming the known ones otherwise) and save it."""
    spec = STUDIES.get_or_fail(name)
    try:
        if spec.realtime:
            study = run_teleop_study(ctx, env, cfg.gain, log=log, script_path=teleop_script)
        else:
            arm = load_arm()
            study = run_study(
                name, spec.title, spec.desired(arm, samples), env.robot, env.inference, arm,
                cfg, cartesian=spec.cartesian, log=log,
            )  # fmt: skip
            fit_check(ctx, env, study, f"study {name}", log)
    except StudyInterrupted as exc:  # nothing done is lost: saved under <name>_partial
        exc.study.provenance.update(provenance)
        path = save_study(exc.study, ctx.paths.studies)
        raise StudyInterrupted(f"{exc}; kept in {path}", exc.study) from None
    study.provenance.update(provenance)
    save_study(study, ctx.paths.studies)
    return study


def fit_check(ctx: CliContext, env: Live, study: StudyResult, source: str, log: Log) -> None:
    """Do the models still fit the robot? One line, and WORKDIR/fit_status.json (never fails
    the study: runs/fit_check.py)."""
    check_study(env.inference, ctx.robot, study, ctx.paths.fit_status, source, log)
