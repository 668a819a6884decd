"""Control loops against live services started by the launcher (the way the CLI runs them):
ILC on the emulator itself, and the real-time teleop loop losing its q_f stream."""

from __future__ import annotations

import itertools
import signal
import threading
import time

import numpy as np
import pytest
from fakes.inference import write_checkpoint

from services.coordinator.clients.live import live
from services.coordinator.clients.teleop import settle, stream_lookahead
from services.coordinator.context import CliContext
from services.coordinator.runs.teleop_compensated import run_compensated
from services.coordinator.runs.teleop_gate import RT_PRIORITY
from services.coordinator.science.methods import robot_plant
from services.coordinator.science.robot_ilc import RobotIlcConfig, robot_ilc
from services.inference.linear import LinearInverse
from services.inference.models import ModelConfig, build_model
from shared.realtime import realtime_section
from shared.robot_description import load_arm
from shared.teleop_script import TwistScript, random_user_script
from shared.transport import ZenohSettings, free_port

pytestmark = pytest.mark.integration


def _ctx(tmp_path, rt_priority: int = 0) -> CliContext:
    return CliContext(
        settings=ZenohSettings(connect=(f"tcp/127.0.0.1:{free_port()}",)),
        workdir=tmp_path,
        rt_priority=rt_priority,
    )


def test_ilc_on_the_emulator_reduces_the_measured_error(tmp_path) -> None:
    arm = load_arm()
    t = np.arange(400) / 100.0
    envelope = np.sin(np.pi * t / t[-1]) ** 2  # starts and ends at rest
    q_d = arm.home + 0.3 * envelope[:, None] * np.sin(2 * np.pi * 0.4 * t)[:, None] * np.linspace(
        1, 0.5, 7
    )
    with live(_ctx(tmp_path), ["robot_emulator"]) as env:
        result = robot_ilc(
            robot_plant(env.robot, q_d[0]),
            q_d,
            config=RobotIlcConfig(iterations=3),
            clamp=lambda u: np.clip(u, arm.lower, arm.upper),
        )
    errors = result.errors
    assert len(errors) == 4 and all(b < a for a, b in itertools.pairwise(errors)), errors
    assert errors[-1] < 0.5 * errors[0], errors


def test_teleop_loop_falls_back_when_the_feedforward_stream_stops(tmp_path) -> None:
    """Kill the inference service mid-run: every later tick plays the robot's linear FIR
    (handed over at the stream's start) with feedback, the event is recorded, and the run
    completes with finite, in-limit data."""
    arm = load_arm()
    models = tmp_path / "models"
    models.mkdir()
    identity = build_model(ModelConfig("inverse", 7, 50, hidden=8, layers=1)).eval()  # q_f = q_d
    write_checkpoint(models / "inverse.pt", identity, arm.fingerprint())
    fir = LinearInverse(ModelConfig("linear", 7, 50, hidden=1, layers=1, linear_skip=True))
    write_checkpoint(models / "linear.pt", fir, arm.fingerprint())  # zero taps: q_f = q_d
    # the tool keeps moving (slow circles) through the kill: a still reference would be held on
    # a stop (the operator letting go), not tracked with the baseline law
    t = np.arange(0, 6.01, 0.1)
    twist = np.zeros((len(t), 6))
    twist[:, 3], twist[:, 4] = 0.02 * np.cos(t), 0.02 * np.sin(t)
    script = TwistScript(t, twist, np.ones(len(t), bool), "linear", "circles")
    # the chain as `flextrack --rt-priority` runs it (a normal process where not permitted):
    # on a loaded shared host the compensation before the kill is otherwise a matter of luck
    ctx = _ctx(tmp_path, rt_priority=RT_PRIORITY)
    with (
        realtime_section(RT_PRIORITY),
        live(ctx, ["robot_emulator", "inference", "teleop"], models_dir=models) as env,
    ):
        env.inference.reload(str(models))
        lookahead = stream_lookahead(env)
        assert lookahead == 24
        settle(env, arm.home)
        inference = next(h for h in env.services.started if h.service == "inference")

        def kill_inference() -> None:
            time.sleep(3.0)
            inference.proc.send_signal(signal.SIGTERM)

        killer = threading.Thread(target=kill_inference)
        killer.start()
        run = run_compensated(
            env, script, 0.4, lookahead, log=lambda _: None, rt_priority=RT_PRIORITY
        )
        killer.join()
    data = run.record.arrays()
    fallback = data["fallback"]
    assert run.mode == "robot"  # the emulator runs the law itself (feedforward mode)
    span = max(run.timing["applied_stamp"]) + 1  # teleop ticks; a loaded host skips some
    assert span > 400 and len(fallback) > 0.5 * span
    # Counted at the robot, per tick (not wall time, which a loaded host stretches): the index
    # each record row played, and the q_f that ever reached the coordinator (the only way one
    # reaches the robot). A tick whose q_f never came must run the baseline law on that very
    # tick (flagged fallback by the robot), never a hold or a stale q_f.
    played = np.array(sorted(run.timing["applied_stamp"]))
    got_qf = set(run.timing["feedforward_at"])
    # (a tick the robot held on a stop, the operator letting go, runs no law at all)
    law = ~data["stopped"]
    never = np.array([n not in got_qf for n in played]) & law
    assert fallback[never].all(), f"ticks {played[never & ~fallback][:5]} lacked q_f, no fallback"
    after = (played > max(got_qf)) & law  # the stream died: every later tick with the law
    assert after.sum() > 100 and fallback[after].all() and fallback[-150:][law[-150:]].all()
    assert (~fallback).sum() > 50  # before the kill the robot compensated (0.5 s at least)
    assert any("no q_f, the robot's linear FIR" in e for e in run.record.events)
    # the levels the robot played: the learned q_f before, its linear filter after; "none"
    # only where q_d itself missed its tick (the robot held: a host stall of ~0.3 s)
    assert run.levels["learned"] > 50 and run.levels["linear"] >= after.sum()
    assert run.levels["none"] <= 0.01 * sum(run.levels.values()), run.levels
    assert np.all(np.isfinite(data["actual"]))
    assert np.all(data["actual"] >= arm.lower - 1e-9) and np.all(data["actual"] <= arm.upper + 1e-9)


@pytest.mark.slow
def test_robot_switches_learned_linear_learned_when_the_stream_pauses(tmp_path) -> None:
    """Freeze the inference service (SIGSTOP) for 1 s mid-run, then let it go on: the robot
    plays the learned q_f, then its linear FIR from the first tick without one, then the
    learned q_f again once it is back in time; no tick without feedforward."""
    arm = load_arm()
    models = tmp_path / "models"
    models.mkdir()
    identity = build_model(ModelConfig("inverse", 7, 50, hidden=8, layers=1)).eval()
    write_checkpoint(models / "inverse.pt", identity, arm.fingerprint())
    fir = LinearInverse(ModelConfig("linear", 7, 50, hidden=1, layers=1, linear_skip=True))
    write_checkpoint(models / "linear.pt", fir, arm.fingerprint())
    script = random_user_script(seed=3, duration_s=8.0)
    ctx = _ctx(tmp_path, rt_priority=RT_PRIORITY)
    with (
        realtime_section(RT_PRIORITY),
        live(ctx, ["robot_emulator", "inference", "teleop"], models_dir=models) as env,
    ):
        env.inference.reload(str(models))
        settle(env, arm.home)
        inference = next(h for h in env.services.started if h.service == "inference")

        def pause_inference() -> None:
            time.sleep(3.0)
            inference.proc.send_signal(signal.SIGSTOP)
            time.sleep(1.0)
            inference.proc.send_signal(signal.SIGCONT)

        pauser = threading.Thread(target=pause_inference)
        pauser.start()
        run = run_compensated(
            env, script, 0.4, stream_lookahead(env), log=lambda _: None, rt_priority=RT_PRIORITY
        )
        pauser.join()
    levels = run.levels
    assert levels["linear"] >= 50 and levels["learned"] > 300 and levels["none"] == 0, levels
    late = np.asarray(run.record.fallback)
    # one stretch of linear ticks in the middle (host hiccups may add a few short ones)
    starts = np.flatnonzero(np.diff(late.astype(int)) == 1)
    ends = np.flatnonzero(np.diff(late.astype(int)) == -1)
    longest = max(e - s for s, e in zip(starts, ends, strict=False))
    assert longest >= 50 and not late[:100].any() and not late[-100:].any()
    assert any("no q_f, the robot's linear FIR" in e for e in run.record.events)
    assert any("q_f back" in e for e in run.record.events)
