"""`flextrack bench ...`: benchmarks over live services (never part of the tests).

flextrack bench emulator            # human tables
flextrack bench emulator --json     # one JSON object on stdout
flextrack bench realtime --seconds 60 --json   # the teleop chain end to end, idle + CPU hog
flextrack bench stop --json         # key released / Space -> the arm stopped, drift
flextrack bench bridge --url 'rr+tcp://baxter-pc:58654?service=Baxter'   # moves the arm
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import typer

from services.coordinator.cli.experiments import MODELS, models_dir  # one --models option
from services.coordinator.cli.output import JSON, console, emit
from services.coordinator.clients.live import live
from services.coordinator.context import Workdir
from services.coordinator.runs.collect import collect
from services.coordinator.runs.host_stalls import HostStallProbe
from services.coordinator.runs.teleop_gate import DEFAULT_SLACK, RT_PRIORITY
from services.coordinator.science import trajectories as tj
from services.coordinator.science.control import DEFAULT_GAIN
from services.coordinator.tools.bench_emulator import (
    bench_realtime_jitter,
    bench_step_mode,
    bench_trajectory_mode,
)
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.realtime import realtime_section
from shared.robot_description import load_arm

commands = typer.Typer()
REPO_ROOT = Path(__file__).resolve().parents[3]


@commands.command("emulator")
def bench_emulator(
    ctx: typer.Context,
    json_output: bool = JSON,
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
            "emulator": {
                k: params.get(k) for k in ("plant", "physics_hz", "rate_hz") if k in params
            },
        },
        json_output,
        "bench emulator",
    )


def _run_json(argv: list[str], env_extra: dict[str, str] | None = None) -> dict:
    """Run a service's own benchmark as a process (services are not imported) and parse
    the one JSON object it prints on stdout."""
    env = {**os.environ, **(env_extra or {})}
    proc = subprocess.run(
        [sys.executable, "-m", *argv], cwd=REPO_ROOT, env=env, capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    try:
        return json.loads(proc.stdout)  # one (possibly indented) object
    except json.JSONDecodeError:
        pass
    for line in reversed(proc.stdout.strip().splitlines()):  # or a JSON line after logs
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"{' '.join(argv)} printed no JSON:\n{proc.stdout[-1000:]}")


@commands.command("bridge")
def bench_bridge(
    json_output: bool = JSON,
    url: str = typer.Option(..., "--url", help="the arm's Robot Raconteur URL"),
    limb: str = typer.Option("left", "--limb", help="left or right"),
    joint: int = typer.Option(0, "--joint", help="joint index excited (0..6)"),
    amplitude: float = typer.Option(0.05, "--amplitude", help="peak, rad (<= 0.2)"),
    seconds: float = typer.Option(20.0, "--seconds", help="excitation length, s"),
) -> None:
    """MOVES THE ARM: one joint excited through the RR bridge's tick (no Zenoh); tick cost,
    repeated samples, delay of the measured joint behind the setpoint, RMS error."""
    console.print(f"bridge to {url}: {limb} joint {joint}, +-{amplitude} rad, {seconds:.0f} s ...")
    argv = ["services.rr_bridge.bench", "--url", url, "--limb", limb, "--joint", str(joint)]
    res = _run_json([*argv, "--amplitude", str(amplitude), "--seconds", str(seconds), "--json"])
    emit(res, json_output, "bench bridge")


@commands.command("teleop")
def bench_teleop(
    json_output: bool = JSON,
    ticks: int = typer.Option(2000, help="QP solves to time"),
    seconds: float = typer.Option(60.0, help="real-time run for the 100 Hz deadline-miss share"),
    rt_priority: int = typer.Option(
        RT_PRIORITY,
        min=0,
        max=99,
        help="SCHED_FIFO for the timed loop, as the chain runs it (0: off)",
    ),
) -> None:
    """QP solve time p50/p99 and the share of 100 Hz ticks that missed their deadline (the
    loop at SCHED_FIFO `rt_priority` where the OS allows it, as `bench realtime` runs the
    teleop service; the JSON says whether it got it)."""
    console.print(f"teleop QP: {ticks} solves, then {seconds:.0f} s at 100 Hz ...")
    argv = ["services.teleop", "--bench", "--bench-ticks", str(ticks), "--bench-seconds"]
    argv += [str(seconds)] + (["--rt-priority", str(rt_priority)] if rt_priority else [])
    res = _run_json(argv)
    emit(res, json_output, "bench teleop")


@commands.command("train")
def bench_train(
    ctx: typer.Context,
    json_output: bool = JSON,
) -> None:
    """Seconds per 1000 training iterations for each model on this CPU, the projected
    paper-scale training time (iterations and evaluations), and the same with nn.GRU."""
    console.print("timing training iterations (fused GRU, then nn.GRU for reference) ...")
    res = _run_json(["services.inference.train", "bench", "--json"])
    projected = res.get("paper_scale_seconds_projected", {})
    res["paper_scale_minutes_projected"] = {k: v / 60 for k, v in projected.items()}
    emit(res, json_output, "bench train")


@commands.command("ilc")
def bench_ilc(
    ctx: typer.Context,
    json_output: bool = JSON,
    models: Path = MODELS,
) -> None:
    """Wall time for RNN + ILC to converge on a 2500-step trajectory, error per iteration."""
    directory = models_dir(ctx.obj, models)
    res = _run_json(["services.inference.bench", "ilc", "--models", str(directory), "--json"])
    emit(res, json_output, "bench ilc")


@commands.command("realtime")
def bench_realtime(
    ctx: typer.Context,
    json_output: bool = JSON,
    seconds: float = typer.Option(60.0, "--seconds", help="length of each phase (idle, hog)"),
    models: Path = MODELS,
    slack: int | None = typer.Option(
        None, help="jitter-buffer slack D, ticks (default: measured on this host at the start)"
    ),
    gain: float = typer.Option(DEFAULT_GAIN, help="feedback gain k"),
    hog_core: int = typer.Option(0, help="core the CPU hog is pinned to"),
    rt_priority: int = typer.Option(
        RT_PRIORITY, min=0, max=99, help="SCHED_FIFO for the chain's 100 Hz paths (0: off)"
    ),
    watched: bool = typer.Option(
        False,
        "--watched",
        help="add a phase with the --record recorder and one extra subscriber on "
        "flextrack/** (`flextrack echo`): their cost in fallback ticks",
    ),
) -> None:
    """Scripted twists -> teleop QP -> BRNN stream -> robot (feedforward mode) for S s, on the
    quiet machine and with a CPU hog (and, --watched, recorded and watched): fallback share,
    lost samples, end-to-end and per-hop latencies, and the fallback share every slack D
    would have given."""
    from services.coordinator.tools.bench_realtime import bench_realtime as run_bench
    from services.coordinator.tools.observe import watching

    directory = models_dir(ctx.obj, models)
    if not (directory / "inverse.pt").is_file():
        raise typer.BadParameter(f"no inverse model in {directory}: run `flextrack train inverse`")
    ctx.obj.rt_priority = ctx.obj.rt_priority or rt_priority  # for the services it starts
    with (
        realtime_section(ctx.obj.rt_priority),  # before the session: its threads inherit it
        live(ctx.obj, ["robot_emulator", "inference", "teleop"], models_dir=directory) as env,
    ):
        env.inference.reload(str(directory))
        logs = Workdir(ctx.obj.workdir.resolve()).logs
        out = logs / "bench-watched.mcap"
        watch = (lambda: watching(ctx.obj.settings, out, logs)) if watched else None
        res = run_bench(
            env, seconds, slack, gain, hog_core, ctx.obj.rt_priority, console.print, watch
        )
    emit(res, json_output, "bench realtime")


@commands.command("stop")
def bench_stop(
    ctx: typer.Context,
    json_output: bool = JSON,
    releases: int = typer.Option(20, min=1, help="key releases to time"),
    spaces: int = typer.Option(10, min=0, help="Space presses (key still held) to time"),
    speed: float = typer.Option(0.05, help="linear key speed, m/s (the keyboard's default)"),
    models: Path = MODELS,
    slack: int = typer.Option(DEFAULT_SLACK, help="jitter-buffer slack D, ticks"),
    gain: float = typer.Option(DEFAULT_GAIN, help="feedback gain k"),
) -> None:
    """Scripted key presses and releases on the live chain with BRNN compensation: release
    (and Space) -> the robot holds / the arm has stopped, and the drift after letting go."""
    from services.coordinator.tools.bench_stop import bench_stop as run_bench

    directory = models_dir(ctx.obj, models)
    if not (directory / "inverse.pt").is_file():
        raise typer.BadParameter(f"no inverse model in {directory}: run `flextrack train inverse`")
    with (
        realtime_section(ctx.obj.rt_priority),
        live(ctx.obj, ["robot_emulator", "inference", "teleop"], models_dir=directory) as env,
    ):
        env.inference.reload(str(directory))
        res = run_bench(env, releases, spaces, gain, slack, speed=speed, log=console.print)
    emit(res, json_output, "bench stop")


@commands.command("inference")
def bench_inference(
    ctx: typer.Context,
    json_output: bool = JSON,
    models: Path = MODELS,
    streams: int = typer.Option(4, help="concurrent streams for the throughput test"),
    seconds: float = typer.Option(
        30.0, min=1.0, max=600.0, help="length of each streaming phase (100 samples/s)"
    ),
    rt_priority: int = typer.Option(
        RT_PRIORITY, min=0, max=99, help="SCHED_FIFO for the service and client (0: off)"
    ),
) -> None:
    """Streaming latency over Zenoh (p50/p99, 1 and N streams, 1 stream while RNN + ILC
    requests run on the same service), the transport floor under it (the same paced round
    trip with no service in it), whole-trajectory filter time. Each streaming phase has the
    host stall probe beside it (`host_stalls`: wakes of an idle FIFO thread that came late),
    so a tail can be told from the host's own. Phases are 30 s: in a 10 s phase the p99 is
    the 10th-worst sample, and one host freeze (measured up to 130 ms here) decides it."""
    directory = models_dir(ctx.obj, models)
    local = _run_json(
        ["services.inference.bench", "inference", "--models", str(directory), "--json"]
    )
    ctx.obj.rt_priority = ctx.obj.rt_priority or rt_priority  # for the service it starts
    with live(ctx.obj, ["inference"], models_dir=directory) as env:
        env.inference.reload(str(directory))
        zenv = ctx.obj.settings.as_env()
        base = ["services.inference.bench", "zenoh", "--robot", ctx.obj.robot, "--json",
                "--rt-priority", str(ctx.obj.rt_priority),
                "--samples", str(round(seconds * 100))]  # fmt: skip

        def phase(argv: list[str]) -> dict:
            rt = ctx.obj.rt_priority
            probe = HostStallProbe.start(seconds + 60.0, rt + 1 if rt else 0)
            try:
                out = _run_json(argv, zenv)
            finally:
                out_host = probe.stop()
            return {**out, "host_stalls": out_host}

        one = phase([*base, "--streams", "1"])
        many = phase([*base, "--streams", str(streams)])
        during_ilc = phase([*base, "--streams", "1", "--ilc-load"])
        floor = phase(["services.inference.bench", "floor", *base[2:]])
    emit(
        {
            **local,
            "rt_priority": ctx.obj.rt_priority,
            "zenoh_1_stream": one,
            f"zenoh_{streams}_streams": many,
            "zenoh_1_stream_during_ilc": during_ilc,
            "zenoh_transport_floor": floor,
        },
        json_output,
        "bench inference",
    )


@commands.command("collect")
def bench_collect(
    ctx: typer.Context,
    json_output: bool = JSON,
    count: int = typer.Option(10, help="trajectories per measurement"),
    length: int = typer.Option(2500, help="samples per trajectory (100 Hz)"),
) -> None:
    """Collection throughput (trajectories per minute) with 1 and with 2 emulators."""
    arm = load_arm()
    params = tj.GeneratorParams(n_samples=length)
    spec = tj.TrainingSetSpec(
        n_random=count // 2, n_sinusoid=count - count // 2, seed=7, params=params
    )
    items = {i.id: i for i in spec.items()}
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items.values()]
    result = {}
    with live(ctx.obj, ["robot_emulator"], emulators=2) as env:
        robots = env.robots(2)[:2]
        for n in (1, 2):
            with tempfile.TemporaryDirectory() as tmp:
                ds = Dataset.create(
                    Path(tmp) / "bench", RobotRecord.from_arm(arm), params.rate_hz, {}, records
                )
                console.print(f"collect: {count} x {length} samples on {n} emulator(s) ...")
                report = collect(
                    ds,
                    lambda tid: tj.generate(items[tid], arm, params),
                    robots[:n],
                    progress=False,
                )
            result[f"{n}_emulator{'s' if n > 1 else ''}"] = {
                "trajectories": len(report.written),
                "seconds": report.seconds,
                "per_minute": report.per_minute,
                "full_set_minutes": 500 / report.per_minute if report.per_minute else None,
            }
    one, two = result["1_emulator"]["per_minute"], result["2_emulators"]["per_minute"]
    result["speedup"] = {"two_vs_one": two / one if one else None}
    emit(result, json_output, "bench collect")


@commands.command("hostile")
def bench_hostile(
    json_output: bool = JSON,
    flood_s: float = typer.Option(5.0, "--flood-s", help="seconds of each flood"),
    flood_hz: float = typer.Option(5000.0, "--flood-hz", help="messages per second of a flood"),
    workdir: Path = typer.Option(None, "--workdir", help="logs and scratch (default: a temp dir)"),
) -> None:
    """The hostile-input and fault campaign on its own loopback router (services it starts
    itself): fuzz, wildcards, the ACL, floods, oversized requests, a killed emulator. Counts
    messages, crashes, limit_violations, unauthorized_accepted, max_refusal_s, info_stall_s,
    and the host stall probe's count over the campaign (host_stalls)."""
    from services.coordinator.tools.hostile import CampaignConfig, run_campaign

    cfg = CampaignConfig(flood_s=flood_s, flood_hz=flood_hz)
    probe = HostStallProbe.start(600.0, 0)  # beside the campaign: a slow `info` may be the host's
    try:
        with tempfile.TemporaryDirectory(prefix="flextrack-hostile-") as tmp:
            root = workdir or Path(tmp)
            result = run_campaign(root, cfg, log=lambda line: console.print(line, highlight=False))
    finally:
        host = probe.stop()
    emit({**result, "host_stalls": host}, json_output, "bench hostile")
