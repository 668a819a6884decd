"""`flextrack bench ...`: benchmarks over live services (never part of the tests).

flextrack bench emulator            # human tables
flextrack bench emulator --json     # one JSON object on stdout
"""

from __future__ import annotations

import typer

from services.coordinator.bench_emulator import (
    bench_realtime_jitter,
    bench_step_mode,
    bench_trajectory_mode,
)
from services.coordinator.live import live
from services.coordinator.output import console, emit
from shared.robot_description import load_arm

commands = typer.Typer()


@commands.command("emulator")
def bench_emulator(
    ctx: typer.Context,
    json_output: bool = typer.Option(False, "--json", help="print one JSON object"),
    step_count: int = typer.Option(500, help="lockstep step round trips to time"),
    jitter_seconds: float = typer.Option(5.0, help="seconds of real-time mode to watch"),
) -> None:
    """Realtime factor of lockstep trajectory mode (2500 steps), lockstep step round trip
    p50/p99 over Zenoh, real-time mode tick jitter p99."""
    arm = load_arm()
    with live(ctx.obj, ["robot_emulator"]) as env:
        console.print("[bold]lockstep trajectory[/] 2500 steps x3 ...")
        traj = bench_trajectory_mode(env.robot, arm)
        console.print(f"[bold]lockstep step[/] {step_count} round trips ...")
        step = bench_step_mode(env.robot, arm, step_count)
        console.print(f"[bold]real-time mode[/] {jitter_seconds:.0f} s ...")
        jitter = bench_realtime_jitter(env.node.session, env.robot, arm, jitter_seconds)
        params = env.robot.info().parameters
    emit(
        {
            "trajectory_mode": traj,
            "step_mode": step,
            "realtime_mode": jitter,
            "emulator": {k: params.get(k) for k in ("physics_hz", "rate_hz") if k in params},
        },
        json_output,
        "bench emulator",
    )
