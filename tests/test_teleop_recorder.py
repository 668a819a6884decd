"""The live teleop recording survives its input: real emulator and teleop processes."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.coordinator.clients import robot as robot_client
from services.coordinator.clients.live import Live
from services.coordinator.clients.robot import RobotClient
from services.coordinator.clients.teleop import settle
from services.coordinator.results.live_teleop import save_live as _save_live
from services.coordinator.runs import teleop_gate
from services.coordinator.runs.teleop_compensated import run_compensated
from services.coordinator.runs.teleop_gate import INPUT_GONE_TICKS, LiveGate
from services.coordinator.runs.teleop_replay import run_baseline_replay
from shared import keys
from shared.codec import encode
from shared.messages import DesiredSetpoint, Twist, now
from shared.robot_description import load_arm
from shared.transport import Node, Router, ZenohSettings, free_port, wait_for_service

REPO = Path(__file__).resolve().parents[1]
ROBOT = "recorder"
ARM = load_arm()


def start(argv: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", *argv], cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT
    )


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


STOP = threading.Event()  # set before the test's session closes


def play_twists(node: Node, seconds: float) -> threading.Thread:
    """A person's input: +x at 3 cm/s for `seconds`, then the input process is gone."""

    def run() -> None:
        pub = node.session.declare_publisher(keys.teleop_twist(ROBOT))
        v = np.array([0, 0, 0, 0.03, 0, 0.0])
        t0 = time.monotonic()
        for k in range(int(seconds * 100)):
            if STOP.is_set():
                break
            pub.put(encode(Twist(seq=k + 1, stamp=now(), twist=v, deadman=True)))
            time.sleep(max(0.0, t0 + (k + 1) / 100 - time.monotonic()))
        pub.undeclare()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@pytest.mark.integration
def test_recording_survives_the_input_and_the_teleop_going_away(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(connect=(endpoint,))
    with Router(endpoint):
        emulator = start(["services.robot_emulator", "--robot", ROBOT, "--connect", endpoint],
                         tmp_path / "emulator.log")  # fmt: skip
        teleop = start(["services.teleop", "--robot", ROBOT, "--connect", endpoint,
                        "--instance", "drv"], tmp_path / "teleop.log")  # fmt: skip
        try:
            with Node(settings, robot=ROBOT, service="coordinator") as node:
                wait_for_service(node.session, "robot_emulator", ROBOT, timeout=60)
                wait_for_service(node.session, "teleop", ROBOT, timeout=60)
                robot = RobotClient(node.session, ROBOT, name="rec-test")
                env = Live(node, None, robot, None)  # type: ignore[arg-type]
                settle(env, ARM.home)
                lines: list[str] = []
                # 1. the input goes away: the run ends cleanly with what it recorded
                play_twists(node, 2.0)
                run = run_compensated(
                    env, None, 0.4, 5, log=lines.append, duration_s=60, use_feedforward=False
                )
                assert "input stopped" in run.ended, (run.ended, lines)
                assert run.source == "drv" and any(
                    "q_d from teleop service drv" in x for x in lines
                )
                ticks = len(run.record.command)
                assert 100 <= ticks < 60 * 100, ticks  # the input's 2 s, on a loaded host fewer
                q = np.array(run.record.actual)
                assert q.shape[0] == ticks and np.ptp(q, axis=0).max() > 0.01  # the arm moved
                # 2. the teleop service dies mid-run: the same, no exception (a new run
                # starts from a reset: a feedforward stream's indices restart there)
                settle(env, ARM.home)
                player = play_twists(node, 10.0)
                seen = threading.Semaphore(0)
                counter = node.session.declare_subscriber(
                    keys.teleop_desired(ROBOT), lambda _s: seen.release()
                )

                def kill_after_100_setpoints() -> None:
                    for _ in range(100):
                        seen.acquire(timeout=30)
                    teleop.send_signal(signal.SIGKILL)

                killer = threading.Thread(target=kill_after_100_setpoints, daemon=True)
                killer.start()
                second = run_compensated(
                    env, None, 0.4, 5, log=lines.append, duration_s=60, use_feedforward=False
                )
                killer.join(timeout=30)
                counter.undeclare()
                STOP.set()
                player.join(timeout=5)
                assert "stopped sending q_d" in second.ended, (second.ended, lines)
                assert len(second.record.command) > 50, (
                    lines,
                    second.lost,
                    len(second.desired_stream),
                )
                robot.close()
            # 3. the recording is saved like the scripted study: data, figure, table
            out = tmp_path / "teleop" / "live-test"
            _save_live(out, {"baseline": run}, {"gain": 0.4, "lookahead": 5, "ended": run.ended})
            for suffix in (".npz", ".png", ".md", ".json"):
                assert out.with_suffix(suffix).stat().st_size > 0, suffix
            saved = np.load(out.with_suffix(".npz"))
            assert saved["actual"].shape == (ticks, 7)
            assert "left_s0" in out.with_suffix(".md").read_text()
        finally:
            stop(teleop)
            stop(emulator)


@pytest.mark.integration
def test_baseline_replay_moves_the_arm_after_the_coordinator_stalls(zenoh_router, tmp_path,
                                                                    monkeypatch):  # fmt: skip
    """The walkthrough's bug: after a live session the baseline replay did not move the arm
    once. The replay sent sample i at its loop's tick, one per tick and never caught up, so
    one stall of the coordinator longer than the playout delay (a loaded host) put every
    later sample behind the index the robot was due to play: all dropped, the arm held."""
    endpoint = zenoh_router.endpoint
    emulator = start(["services.robot_emulator", "--robot", ROBOT, "--connect", endpoint],
                     tmp_path / "emulator.log")  # fmt: skip
    try:
        with Node(zenoh_router.settings, robot=ROBOT, service="coordinator") as node:
            wait_for_service(node.session, "robot_emulator", ROBOT, timeout=60)
            robot = RobotClient(node.session, ROBOT, name="replay-test")
            env = Live(node, None, robot, None)  # type: ignore[arg-type]
            ramp = np.clip(np.arange(300) / 150.0, 0.0, 1.0)  # 1.5 s ramp, then 1.5 s still
            q_d = ARM.home + 0.3 * ramp[:, None] * (np.arange(7) == 3)
            calls, encode = itertools.count(), robot_client.encode

            def stalling(msg):  # the coordinator descheduled for 0.1 s at the 20th command
                if next(calls) == 20:
                    time.sleep(0.1)
                return encode(msg)

            monkeypatch.setattr(robot_client, "encode", stalling)
            robot.reset(ARM.home)
            replay = run_baseline_replay(env, q_d, 0.4, 24)
            robot.close()
    finally:
        stop(emulator)
    rec = replay.record.arrays()
    assert len(rec["actual"]) >= 250, len(rec["actual"])
    # ticks the robot had no q_d for (it held): all after the stall before the fix; a few
    # here when the loaded host stalls longer than the 270 ms delay
    held = int(rec["fallback"].sum())
    assert held <= 0.25 * len(rec["actual"]), held
    assert abs(rec["actual"][-1, 3] - q_d[-1, 3]) < 0.05, (rec["actual"][-1, 3], q_d[-1, 3])


def _sp(status: str, source: str = "a") -> DesiredSetpoint:
    return DesiredSetpoint(
        seq=1, stamp=0.0, position=ARM.home, joint_velocity=np.zeros(7), status=status,
        source=source,
    )  # fmt: skip


def test_live_gate_one_source_and_the_input_going_away():
    lines: list[str] = []
    gate = LiveGate(live=True, log=lines.append)
    assert gate.accept(_sp("input_lost", "a")) and not gate.accept(_sp("ok", "b"))
    assert not gate.accept(_sp("ok", "b")) and len(lines) == 2  # each intruder named once
    # waiting for a person to start driving never ends the run
    assert not any(gate.input_gone(_sp("input_lost")) for _ in range(3 * INPUT_GONE_TICKS))
    assert not gate.input_gone(_sp("ok"))
    lost = [gate.input_gone(_sp("input_lost")) for _ in range(INPUT_GONE_TICKS)]
    assert lost[-1] and not any(lost[:-1])
    scripted = LiveGate(live=False)
    assert not scripted.input_gone(_sp("ok")) and not any(
        scripted.input_gone(_sp("input_lost")) for _ in range(2 * INPUT_GONE_TICKS)
    )


def test_teleop_study_compares_runs_on_the_same_q_d_samples():
    """Two runs of one stream that lost different samples (robot ticks skipped on a loaded
    host) are compared sample by sample, not row by row (the walkthrough's table compared
    the baseline against q_d shifted by up to 1.3 s)."""
    from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun
    from services.coordinator.science.teleop import teleop_study

    q_d = ARM.home + np.linspace(0, 0.5, 200)[:, None] * (np.arange(7) == 3)

    def run(played: list[int], lag: int) -> RealtimeRun:
        rec = RealtimeRecord()
        for n in played:  # this run tracks q_d `lag` samples late
            rec.desired.append(q_d[n]), rec.feedforward.append(q_d[n])
            rec.command.append(q_d[n]), rec.actual.append(q_d[max(n - lag, 0)])
            rec.fallback.append(False), rec.index.append(n)
        return RealtimeRun(rec, q_d, np.array([]))

    runs = {
        "brnn_realtime": run([n for n in range(200) if n % 7], lag=0),  # every 7th lost
        "baseline": run(list(range(30)) + list(range(60, 200)), lag=2),  # 30 lost in a row
    }
    study = teleop_study(runs, 0.4, {}, "t")
    common = [n for n in range(200) if n % 7 and not 30 <= n < 60]
    assert np.array_equal(study.desired, q_d[common])
    assert study.runs["brnn_realtime"].error.linf.max() == 0.0  # compared with its own q_d
    step = 0.5 / 199
    assert np.isclose(study.runs["baseline"].error.linf[3], 2 * step)  # its lag, no more


def test_teleop_study_notes_say_which_fallbacks_followed_a_host_stall():
    """The scripted study runs the host stall probe beside its compensated run: its notes
    carry the probe's counts and the fallback ticks that followed a freeze."""
    from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun
    from services.coordinator.science.teleop import teleop_study

    q_d = ARM.home + np.zeros((50, 7))
    rec = RealtimeRecord()
    for n in range(50):
        rec.desired.append(q_d[n]), rec.feedforward.append(q_d[n])
        rec.command.append(q_d[n]), rec.actual.append(q_d[n])
        rec.fallback.append(n in (10, 40)), rec.index.append(n)
    applied = {n: 100.0 + 0.01 * n for n in range(50)}
    host = {"late_over_5ms": 2, "stalls": [[100.0, 45.0], [100.2, 6.0]]}  # a freeze before 10
    run = RealtimeRun(rec, q_d, np.array([]), mode="robot",
                      timing={"applied_stamp": applied}, host_stalls=host)  # fmt: skip
    baseline = RealtimeRun(rec, q_d, np.array([]))
    notes = (
        teleop_study({"baseline": baseline, "brnn_realtime": run}, 0.4, {}, "t")
        .runs["brnn_realtime"]
        .notes
    )
    assert notes["host_stalls"] == {"late_over_5ms": 2}
    assert notes["attributed_to_host"]["fallback_ticks"] == 2
    assert notes["attributed_to_host"]["fallback_after_host_stall"] == 1  # 40: 6 ms is too little


def test_a_faulted_robot_stops_the_run_in_one_line_naming_why() -> None:
    """States flagged FLAG_FAULT: the run stops with the robot's own reason (robot/info),
    in one line, instead of recording an arm that no longer moves."""
    from types import SimpleNamespace

    from shared.robot import RobotFaulted

    info = SimpleNamespace(parameters={"fault": "robot reports an e-stop (state flags 0x4)"})
    robot = SimpleNamespace(robot="baxter", client="me", info=lambda refresh=False: info)
    teleop_gate.check_commander("me", robot, 1, faulted=False)  # healthy: nothing
    with pytest.raises(RobotFaulted) as err:
        teleop_gate.check_commander("me", robot, 1, faulted=True)
    assert "faulted: robot reports an e-stop" in str(err.value) and "\n" not in str(err.value)
