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

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from services.coordinator.cli.output import JSON, fail, out, print_json
from services.coordinator.clients.robot import endpoint_identity_problem
from services.coordinator.context import CliContext
from services.coordinator.orchestration.launcher import EMULATOR, EmbeddedServices, load_compose
from services.coordinator.orchestration.procs import (
    ServiceStartError,
    load_state,
    save_state,
    stop_processes,
)
from services.coordinator.runs.fit_check import status_rows
from shared import keys, transport
from shared.codec import DecodeError
from shared.health import probe_router
from shared.messages import InfoRequest, ModelInfo, RobotInfo, TeleopInfo
from shared.robot_description import LIMBS, load_arm

commands = typer.Typer()
console = out  # this module's tables and listings go to stdout


def _state_path(ctx: CliContext) -> Path:
    return ctx.paths.services_state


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
        fail(str(exc).strip("'\""))
    try:
        save_state(_state_path(cli), running.endpoint, running.started)
    except BaseException:  # without a state file `down` could not find them: stop them now
        running.stop()
        raise
    table = Table(title=f"flextrack services on {running.endpoint}")
    for col in ("service", "robot", "pid", "state", "log"):
        table.add_column(col)
    for h in running.started:
        robot = "-" if h.liveliness is None else h.robot
        table.add_row(h.name, robot, str(h.pid), "[green]started, announced", h.log)
    for name in running.reused:
        table.add_row(name, "", "", "already running", "")
    console.print(table)
    console.print(f"state: {_state_path(cli)}   stop with: flextrack down")


INFO_TIMEOUT_S = 1.0  # per service: status must not hang on one that does not answer


def service_health(session: Any, service: str, robot: str) -> str:
    """One line on how a service is doing, from its own info endpoint: the robot's mode, tick
    jitter and missed ticks, the teleop loop's late and skipped ticks, the models loaded."""
    ask = InfoRequest()
    try:
        if service in ("robot_emulator", "rr_bridge"):
            info = transport.request(
                session, keys.robot_info(robot), ask, RobotInfo, INFO_TIMEOUT_S
            )
            # a fake or old endpoint under this id is not healthy, whatever else it says
            problems = [endpoint_identity_problem(info, load_arm(limb=limb)) for limb in LIMBS]
            if all(problems):
                return f"[red]refused: {problems[0]}"
            p = info.parameters
            parts = [str(p.get("mode", info.kind))]
            if "tick_jitter_p99_ms" in p:
                parts.append(f"tick jitter p99 {p['tick_jitter_p99_ms']:.1f} ms")
            if "realtime_missed_ticks" in p:
                parts.append(f"{p['realtime_missed_ticks']} ticks missed")
            return ", ".join(parts)
        if service == "teleop":
            info = transport.request(
                session, keys.teleop_info(robot), ask, TeleopInfo, INFO_TIMEOUT_S
            )
            p = info.parameters
            return f"{p['ticks']} ticks, {p['missed']} late, {p['skipped']} skipped ({info.source})"
        if service == "inference":
            info = transport.request(
                session, keys.inference_info(robot), ask, ModelInfo, INFO_TIMEOUT_S
            )
            return "models: " + (", ".join(sorted(info.models)) or "none")
    except (transport.NoReply, transport.RemoteError, DecodeError, KeyError, TypeError) as exc:
        return f"no info ({type(exc).__name__})"
    return ""


@commands.command()
def status(ctx: typer.Context) -> None:
    """Each process `up` started (alive? announced?) and every service on the network, with
    what its info endpoint says (robot tick jitter and missed ticks, teleop loop, models)."""
    cli: CliContext = ctx.obj
    handles = load_state(_state_path(cli))
    endpoint = cli.settings.router_endpoint
    router = probe_router(endpoint, cli.settings.config_file)
    announced: list[transport.ServiceInstance] = []
    health: dict[tuple[str, str], str] = {}
    if router == "zenoh":
        with transport.open_session(replace(cli.settings, mode="client"), retries=2.0) as s:
            announced = transport.discover(s, timeout=1.0)
            for robot, service in sorted({(a.robot, a.service) for a in announced}):
                health[robot, service] = service_health(s, service, robot)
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
            "-" if h.liveliness is None else h.robot,
            str(h.pid),
            "[green]alive" if h.alive() else "[red]gone",
            "[green]yes" if ok else "[red]no",
        )
    console.print(table if handles else "no processes started by `flextrack up`")
    net = Table(title=f"announced on {endpoint} (router: {router})")
    for col in ("robot", "service", "instance", "health (its info endpoint)"):
        net.add_column(col)
    for a in announced:
        net.add_row(a.robot, a.service, a.instance, health.get((a.robot, a.service), ""))
    console.print(net)
    _fit_table(cli)


def _fit_table(cli: CliContext) -> None:
    """The latest fit verdict per robot per model (WORKDIR/fit_status.json), if any."""
    rows = status_rows(cli.paths.fit_status)
    if not rows:
        return
    table = Table(title=f"model fit, latest tracked run ({cli.paths.fit_status})")
    cols = ("robot", "model", "verdict", "error vs nominal", "worst joint", "threshold", "run",
            "when")  # fmt: skip
    for col in cols:
        table.add_column(col)
    for robot, model, verdict, ratio, threshold, source, when, joint in rows:
        style = "green" if verdict == "fits" else "red"
        table.add_row(robot, model, f"[{style}]{verdict}[/]", ratio, joint, threshold, source, when)
    if any(row[2] != "fits" for row in rows):
        table.caption = "a model that no longer fits: `flextrack adapt` adapts it to this arm"
    console.print(table)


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


@commands.command("check-robot")
def check_robot(
    ctx: typer.Context,
    robot: str = typer.Option(None, "--robot", help="robot id (default: the global --robot)"),
    as_json: bool = JSON,
    move: float = typer.Option(0.05, "--move", help="joint-0 move of the response check, rad"),
    rate_tolerance: float = typer.Option(
        0.1, "--rate-tolerance", help="relative deviation from the 100 Hz state rate allowed"
    ),
    drill: bool = typer.Option(
        False,
        "--drill",
        help="also the fault drills: you stop the robot's state and press "
        "the e-stop when asked (stale, estop points)",
    ),
) -> None:
    """Check a live robot endpoint against the contract in docs/protocol.md (moves it a little).

    With --drill, at the end, it asks you (on stderr) to stop the robot's state (pause its
    driver, pull its network cable), then to let it flow again, then to press the e-stop,
    then to release it and re-enable the arm; it waits for each (up to 30 s). An emulator
    started with --emulate-faults takes these as signals: kill -HUP (freeze / unfreeze its
    sensor), -USR1 / -USR2 (e-stop / release)."""
    from services.coordinator.tools.conformance import (
        ConformanceConfig,
        results_json,
        run_conformance,
    )

    cli: CliContext = ctx.obj
    robot_id = robot or cli.robot
    arms = tuple(load_arm(limb=limb) for limb in LIMBS)  # a bridge may serve either arm
    if not cli.embedded:  # started elsewhere (containers): wait their start time, start nothing
        with EmbeddedServices(replace(cli, robot=robot_id), [EMULATOR]):
            pass
    if probe_router(cli.settings.router_endpoint, cli.settings.config_file) != "zenoh":
        fail(f"no zenoh router at {cli.settings.router_endpoint} (start one: flextrack up)")
    with transport.open_session(replace(cli.settings, mode="client"), retries=2.0) as session:
        config = ConformanceConfig(move_rad=move, rate_tolerance=rate_tolerance)
        results = run_conformance(session, robot_id, arms, config, _ask if drill else None)
    if as_json:
        print_json({"robot": robot_id, **results_json(results)}, indent=2)
    else:
        table = Table(title=f"robot endpoint conformance: {robot_id}")
        for col in ("point", "result", "detail"):
            table.add_column(col)
        for r in results:
            verdict = "[yellow]not run" if not r.ran else "[green]pass" if r.passed else "[red]FAIL"
            table.add_row(r.name, verdict, r.detail)
        console.print(table)
    if not all(r.passed for r in results):
        raise typer.Exit(1)


DRILLS = {
    "stale": "make the robot's state stop now: pause its driver (kill -STOP) or pull its "
    "network cable (an emulator with --emulate-faults: kill -HUP)",
    "resume": "let the robot's state flow again (kill -CONT, the cable back; the emulator: "
    "kill -HUP again)",
    "estop": "press the e-stop now (the emulator: kill -USR1)",
    "release": "release the e-stop and re-enable the arm (the emulator: kill -USR2)",
}


def _ask(step: str) -> None:
    """A drill's instruction to the person at the arm (stderr; the check then waits)."""
    from services.coordinator.cli.output import console as err

    err.print(f"[bold yellow]DRILL:[/] {DRILLS[step]}; waiting up to 30 s", soft_wrap=True)


def _zenoh_session(cli: CliContext):
    if probe_router(cli.settings.router_endpoint, cli.settings.config_file) != "zenoh":
        fail(f"no zenoh router at {cli.settings.router_endpoint} (start one: flextrack up)")
    return transport.open_session(replace(cli.settings, mode="client"), retries=2.0)


def _loop(duration: float | None, body) -> None:
    """Call `body()` until it returns False, Ctrl-C, SIGTERM or `duration` s; then return
    normally, so the caller finishes its file or prints its summary."""
    import signal

    stop = threading.Event()
    previous = None
    with contextlib.suppress(ValueError):  # signals only in the main thread
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    deadline = None if duration is None else time.monotonic() + duration
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if body() is False:
                break
    except KeyboardInterrupt:
        pass
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


@commands.command()
def record(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", help="MCAP file to write"),
    key: str = typer.Option("flextrack/**", "--key", help="key expression to record"),
    duration: float = typer.Option(None, "--duration", help="s (default: until Ctrl-C)"),
) -> None:
    """Record every flextrack stream to MCAP (JSON-schema channels, for Foxglove)."""
    from services.coordinator.tools.observe import McapRecorder

    with _zenoh_session(ctx.obj) as session:
        recorder = McapRecorder(session, out, key)
        Console(stderr=True).print(f"recording {key} to {out} (Ctrl-C to stop)")
        try:
            _loop(duration, lambda: time.sleep(0.1))
        finally:
            recorder.close()
    table = Table(title=f"{out}")
    for col in ("channel", "type", "messages"):
        table.add_column(col)
    for (k, name), n in sorted(recorder.counts.items()):
        table.add_row("/" + k, name, str(n))
    console.print(table)
    if recorder.undecodable or recorder.dropped:
        console.print(f"skipped {recorder.undecodable} undecodable, {recorder.dropped} dropped")


def _watch(
    cli: CliContext, key: str, duration: float | None, poll_s: float,
    handle: Callable[[Any], bool | None],
) -> None:  # fmt: skip
    """Subscribe to `key` and call `handle(sample)` (None: nothing within `poll_s`) until it
    returns False, Ctrl-C, SIGTERM or `duration` s; the subscriber and session then close."""
    from services.coordinator.tools.observe import SampleQueue

    with _zenoh_session(cli) as session:
        samples = SampleQueue(session, key)
        try:
            _loop(duration, lambda: handle(samples.get(timeout=poll_s)))
        finally:
            samples.close()


@commands.command()
def echo(
    ctx: typer.Context,
    key: str = typer.Argument(..., help="key expression, e.g. flextrack/baxter/robot/state"),
    count: int = typer.Option(0, "--count", help="stop after N messages (0: until Ctrl-C)"),
    duration: float = typer.Option(None, "--duration", help="stop after this many s"),
) -> None:
    """Print each message on KEY, decoded (one JSON line per message)."""
    from services.coordinator.tools.observe import decode_any, summarize, to_jsonable

    seen = 0

    def show_one(s) -> bool:
        nonlocal seen
        if s is None:
            return True
        try:
            msg = decode_any(s.data)
            body = json.dumps(summarize(to_jsonable(msg)))
            sys.stdout.write(f"{s.key} {msg.SCHEMA_NAME} {body}\n")
        except Exception as exc:  # not a flextrack message: say so, keep going
            sys.stdout.write(f"{s.key} <{len(s.data)} bytes: {exc}>\n")
        sys.stdout.flush()
        seen += 1
        return not (count and seen >= count)

    _watch(ctx.obj, key, duration, 0.1, show_one)


@commands.command()
def hz(
    ctx: typer.Context,
    key: str = typer.Argument(..., help="key expression (wildcards: one line per key)"),
    window: float = typer.Option(2.0, "--window", help="averaging window, s"),
    duration: float = typer.Option(None, "--duration", help="stop after this many s"),
) -> None:
    """Print the rate of each key matching KEY every second (rate, gap min/max/std)."""
    from services.coordinator.tools.observe import rate_stats

    arrivals: dict[str, list[float]] = {}
    next_print = time.monotonic() + 1.0

    def take_one(s) -> None:
        nonlocal next_print
        if s is not None:
            arrivals.setdefault(s.key, []).append(s.t_ns * 1e-9)
        if time.monotonic() >= next_print:
            next_print += 1.0
            _print_rates(arrivals, window, rate_stats)

    _watch(ctx.obj, key, duration, 0.05, take_one)
    _print_rates(arrivals, window, rate_stats)


def _print_rates(arrivals: dict[str, list[float]], window: float, rate_stats) -> None:
    now_s = time.time()
    if not arrivals:
        sys.stdout.write("no messages yet\n")
    for k, times in sorted(arrivals.items()):
        times[:] = [t for t in times if t >= now_s - window]
        st = rate_stats(np.array(times))
        gaps = (
            f"  gap min {st['gap_min_ms']:.1f} max {st['gap_max_ms']:.1f} "
            f"std {st['gap_std_ms']:.2f} ms" if "gap_min_ms" in st else ""
        )  # fmt: skip
        sys.stdout.write(f"{k}: {st['rate_hz']:.1f} Hz over {int(st['samples'])} msgs{gaps}\n")
    sys.stdout.flush()
