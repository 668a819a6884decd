"""Deployment and observability commands: up, status, down, check-robot, record, echo, hz.

flextrack up                          # router + emulator + inference + teleop, detached
flextrack up --emulators 2 --services robot_emulator
flextrack status                      # our processes, and everything announced
flextrack down                        # stops what `up` started (nothing else)
flextrack check-robot --robot baxter --json
flextrack record --out run.mcap       # every flextrack/** stream, until Ctrl-C
flextrack echo flextrack/baxter/robot/state
flextrack hz flextrack/baxter/robot/state
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from services.coordinator.context import CliContext
from services.coordinator.launcher import EmbeddedServices, load_compose
from services.coordinator.procs import (
    ServiceStartError,
    load_state,
    probe_router,
    save_state,
    stop_processes,
)
from shared import transport

commands = typer.Typer()
console = Console()
STATE_FILE = "services.json"


def _state_path(ctx: CliContext) -> Path:
    return ctx.workdir / STATE_FILE


def _fail(message: str) -> None:
    Console(stderr=True).print(f"[red]error:[/red] {message}", highlight=False)
    raise typer.Exit(1)


@commands.command()
def up(
    ctx: typer.Context,
    services: str = typer.Option(
        None, "--services", help="comma-separated compose services (default: all long-running)"
    ),
    emulators: int = typer.Option(1, "--emulators", help="emulator instances: robot ids R, R-2"),
    models: Path = typer.Option(None, "--models", help="model directory for inference"),
    compose_file: Path = typer.Option(None, "--compose", help="compose file (default: repo's)"),
) -> None:
    """Start the compose services as local processes, detached; wait until announced."""
    cli: CliContext = ctx.obj
    compose = load_compose(compose_file)
    names = services.split(",") if services else compose.long_running
    names = [n.strip() for n in names if n.strip()]
    try:
        running = EmbeddedServices(cli, names, emulators, models, compose=compose, detach=True)
        running.start()
    except (ServiceStartError, KeyError, ValueError) as exc:
        _fail(str(exc).strip("'\""))
    try:
        save_state(_state_path(cli), running.endpoint, running.started)
    except BaseException:  # without a state file `down` could not find them: stop them now
        running.stop()
        raise
    table = Table(title=f"flextrack services on {running.endpoint}")
    for col in ("service", "robot", "pid", "state", "log"):
        table.add_column(col)
    for h in running.started:
        table.add_row(h.name, h.robot, str(h.pid), "[green]started, announced", h.log)
    for name in running.reused:
        table.add_row(name, "", "", "already running", "")
    console.print(table)
    console.print(f"state: {_state_path(cli)}   stop with: flextrack down")


@commands.command()
def status(ctx: typer.Context) -> None:
    """Each process `up` started (alive? announced?) and every service on the network."""
    cli: CliContext = ctx.obj
    handles = load_state(_state_path(cli))
    endpoint = cli.settings.router_endpoint
    router = probe_router(endpoint, cli.settings.config_file)
    announced: list[transport.ServiceInstance] = []
    if router == "zenoh":
        with transport.open_session(replace(cli.settings, mode="client"), retries=2.0) as s:
            announced = transport.discover(s, timeout=1.0)
    seen = {(a.robot, a.service) for a in announced}
    table = Table(title=f"started by `flextrack up` ({_state_path(cli)})")
    for col in ("service", "robot", "pid", "process", "announced"):
        table.add_column(col)
    for h in handles:
        if h.liveliness is None:
            ok = h.alive() and router == "zenoh"
        else:
            ok = (h.robot, h.liveliness) in seen
        table.add_row(
            h.name,
            h.robot,
            str(h.pid),
            "[green]alive" if h.alive() else "[red]gone",
            "[green]yes" if ok else "[red]no",
        )
    console.print(table if handles else "no processes started by `flextrack up`")
    net = Table(title=f"announced on {endpoint} (router: {router})")
    for col in ("robot", "service", "instance"):
        net.add_column(col)
    for a in announced:
        net.add_row(a.robot, a.service, a.instance)
    console.print(net)


@commands.command()
def down(ctx: typer.Context, timeout: float = typer.Option(5.0, help="s before SIGKILL")) -> None:
    """Stop every process `flextrack up` started (by pid and start time; nothing else)."""
    cli: CliContext = ctx.obj
    path = _state_path(cli)
    handles = load_state(path)
    if not handles:
        console.print(f"nothing to stop (no state in {path})")
        return
    alive = [h for h in handles if h.alive()]
    killed = stop_processes(list(reversed(alive)), timeout)  # services first, router last
    for h in handles:
        how = "gone already" if h not in alive else ("killed" if h.name in killed else "stopped")
        console.print(f"{h.name:<20} pid {h.pid:<8} {how}")
    path.unlink(missing_ok=True)


def _print_json(obj: object) -> None:
    sys.stdout.write(json.dumps(obj, indent=2) + "\n")


@commands.command("check-robot")
def check_robot(
    ctx: typer.Context,
    robot: str = typer.Option(None, "--robot", help="robot id (default: the global --robot)"),
    as_json: bool = typer.Option(False, "--json", help="one JSON object instead of a table"),
    move: float = typer.Option(0.05, "--move", help="joint-0 move of the response check, rad"),
    rate_tolerance: float = typer.Option(
        0.1, "--rate-tolerance", help="relative deviation from the 100 Hz state rate allowed"
    ),
) -> None:
    """Check a live robot endpoint against the contract in docs/protocol.md (moves it a little)."""
    from services.coordinator.conformance import ConformanceConfig, results_json, run_conformance
    from shared.robot_description import load_arm

    cli: CliContext = ctx.obj
    robot_id = robot or cli.robot
    if probe_router(cli.settings.router_endpoint, cli.settings.config_file) != "zenoh":
        _fail(f"no zenoh router at {cli.settings.router_endpoint} (start one: flextrack up)")
    with transport.open_session(replace(cli.settings, mode="client"), retries=2.0) as session:
        config = ConformanceConfig(move_rad=move, rate_tolerance=rate_tolerance)
        results = run_conformance(session, robot_id, load_arm(), config)
    if as_json:
        _print_json({"robot": robot_id, **results_json(results)})
    else:
        table = Table(title=f"robot endpoint conformance: {robot_id}")
        for col in ("point", "result", "detail"):
            table.add_column(col)
        for r in results:
            table.add_row(r.name, "[green]pass" if r.passed else "[red]FAIL", r.detail)
        console.print(table)
    if not all(r.passed for r in results):
        raise typer.Exit(1)
