"""flextrack: the coordinator CLI (the paper's MATLAB script, as a command line).

    flextrack demo                     # the whole pipeline, reduced scale
    flextrack coupling                 # Fig. 2: move joint 4 only, watch the others
    flextrack bench emulator --json    # realtime factor, step round trip, tick jitter

Each command uses the services already running on the Zenoh network (found by liveliness)
or starts an embedded set for its own duration.
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

from services.coordinator.cli.output import error_line
from services.coordinator.context import CliContext
from shared.errors import FlextrackError
from shared.keys import DEFAULT_ROBOT
from shared.transport import ZenohSettings

app = typer.Typer(
    help=__doc__, no_args_is_help=True, add_completion=False, pretty_exceptions_show_locals=False
)
bench = typer.Typer(
    help="Benchmarks: human tables, or one JSON object with --json.", no_args_is_help=True
)
app.add_typer(bench, name="bench")


PLANT = typer.Option(
    None,
    "--plant",
    help="plant of the emulators this command starts: baxter (default), ideal, "
    "twin (baxter without its run-to-run noise)",
)
VARIANT = typer.Option(
    None,
    "--variant",
    help="a changed arm for the emulators this command starts: payload-2kg, worn, "
    "unit-<seed> (a second unit)",
)


@app.callback()
def _global(
    ctx: typer.Context,
    robot: str = typer.Option(
        DEFAULT_ROBOT,
        "--robot",
        envvar="FLEXTRACK_ROBOT",
        help="robot id (key prefix flextrack/<robot>/)",
    ),
    connect: str = typer.Option(
        None, "--connect", help="zenoh router endpoint(s), comma-separated"
    ),
    zenoh_config: Path = typer.Option(None, "--zenoh-config", help="zenoh JSON5 config file"),
    workdir: Path = typer.Option(
        Path(os.environ.get("FLEXTRACK_WORKDIR", "runs")),
        "--workdir",
        help="where datasets, models, reports, teleop recordings and logs go (relative to the "
        "current folder; env FLEXTRACK_WORKDIR)",
    ),
    no_embedded: bool = typer.Option(
        False, "--no-embedded", help="fail instead of starting services that are not running"
    ),
    record: Path = typer.Option(
        None,
        "--record",
        help="record every flextrack stream of this command to FILE.mcap (before the command: "
        "flextrack --record run.mcap teleop)",
    ),
    rt_priority: int = typer.Option(
        0,
        "--rt-priority",
        envvar="FLEXTRACK_RT_PRIORITY",
        min=0,
        max=99,
        help="SCHED_FIFO priority for the 100 Hz paths of started services and the teleop "
        "relay (0: off)",
    ),
    plant: str = PLANT,
    variant: str = VARIANT,
) -> None:
    settings = ZenohSettings.from_env(
        connect=connect, config_file=str(zenoh_config) if zenoh_config else None
    )
    ctx.obj = CliContext(
        settings=settings,
        robot=robot,
        workdir=workdir,
        embedded=not no_embedded,
        record=record,
        rt_priority=rt_priority,
        plant=plant,
        variant=variant,
    )


def _mount(module_app: typer.Typer, target: typer.Typer) -> None:
    """Flatten a command module's commands into `target` (no extra sub-group level)."""
    target.registered_commands.extend(module_app.registered_commands)
    target.registered_groups.extend(module_app.registered_groups)


def _register() -> None:
    from services.coordinator.cli import adapt as cmd_adapt
    from services.coordinator.cli import bench as cmd_bench
    from services.coordinator.cli import data as cmd_data
    from services.coordinator.cli import demo as cmd_demo
    from services.coordinator.cli import deploy as cmd_deploy
    from services.coordinator.cli import experiments as cmd_experiments
    from services.coordinator.cli import realism as cmd_realism

    _mount(cmd_demo.commands, app)
    _mount(cmd_data.commands, app)
    _mount(cmd_adapt.commands, app)
    _mount(cmd_experiments.commands, app)
    _mount(cmd_deploy.commands, app)
    _mount(cmd_realism.commands, app)
    _mount(cmd_bench.commands, bench)


_register()


def main() -> None:
    """Failures that are the user's or the environment's, not bugs (every FlextrackError,
    and a wait that timed out), end as one clear line and exit status 1."""
    try:
        app()
    except (FlextrackError, TimeoutError) as exc:
        error_line(str(exc))
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
