"""Recordings never lie: a live run cut short (Ctrl-C in or before a replay) is saved whole,
and only what every run covers is compared, saying so. The coordinator's own save path, with
the runs' loops replaced by recorded ones (no Zenoh: the loops have their own tests)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from services.coordinator.cli import experiments
from services.coordinator.context import CliContext
from services.coordinator.results.live_teleop import save_live
from services.coordinator.runs import teleop as teleop_run
from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun
from shared.robot_description import load_arm

ARM = load_arm()
DRIVE = 3000  # the person's 30 s drive
IDLE = 189  # ticks of the drive before the first key (what the truncated table kept)


def _run(ticks: int, ended: str, lag: float, fallback_at: tuple[int, ...] = ()) -> RealtimeRun:
    t = np.arange(ticks)[:, None] / 100.0
    moving = np.clip(t - IDLE / 100.0, 0, None)
    q_d = ARM.home + 0.05 * np.sin(0.8 * moving + np.arange(7))
    q = ARM.home + 0.05 * np.sin(0.8 * np.clip(moving - lag, 0, None) + np.arange(7))
    rec = RealtimeRecord(
        desired=list(q_d), feedforward=list(q_d), command=list(q_d), actual=list(q),
        fallback=[i in fallback_at for i in range(ticks)], index=list(range(ticks)),
    )  # fmt: skip
    return RealtimeRun(rec, q_d, np.array([12.0, 14.0]), mode="robot", ended=ended)


class _Env:
    """What record_live touches besides the patched loops."""

    def __init__(self, interrupt_reset: bool):
        self.interrupt_reset = interrupt_reset
        self.robot = SimpleNamespace(reset=self._reset)
        self.inference = SimpleNamespace(info=lambda: SimpleNamespace(models={"inverse": {}}))

    def _reset(self, _q) -> None:
        if self.interrupt_reset:
            raise KeyboardInterrupt


@pytest.mark.parametrize("interrupt_reset", [False, True], ids=["in-replay", "before-replay"])
def test_ctrl_c_at_the_baseline_keeps_the_whole_drive(monkeypatch, tmp_path, interrupt_reset):
    drive = _run(DRIVE, "Ctrl-C", lag=0.05, fallback_at=(500, 501, 502))
    replay = _run(IDLE, "Ctrl-C", lag=0.1)  # the baseline stopped by Ctrl-C after 1.9 s
    monkeypatch.setattr(teleop_run, "stream_lookahead", lambda env: 24)
    monkeypatch.setattr(teleop_run, "settle", lambda env, q0: None)
    monkeypatch.setattr(teleop_run, "run_compensated", lambda *a, **k: drive)
    monkeypatch.setattr(teleop_run, "run_baseline_replay", lambda *a, **k: replay)
    cli = CliContext(workdir=tmp_path)
    env = _Env(interrupt_reset)
    out, runs, meta = teleop_run.record_live(cli, env, 30.0, True, True, 0.4)
    assert set(runs) == ({"brnn_realtime"} if interrupt_reset else {"brnn_realtime", "baseline"})
    save_live(out, runs, {**meta, "models": {}})

    table = json.loads(out.with_suffix(".json").read_text())
    md = out.with_suffix(".md").read_text()
    assert table["whole_drive"]["samples"] == DRIVE  # the whole drive, not the first 189
    assert table["figure"]["samples"] == DRIVE
    assert np.load(out.with_suffix(".npz"))["actual"].shape == (DRIVE, 7)
    assert Path(out.with_suffix(".png")).stat().st_size > 0
    assert "the whole drive" in md and "left_s0" in md
    if interrupt_reset:
        assert table["samples"] == DRIVE and "whole drive, 3000 ticks" in table["coverage"]
    else:  # compared over what both runs cover, and the table says so
        assert table["samples"] == IDLE and set(table["methods"]) == {"brnn_realtime", "baseline"}
        assert f"the {IDLE} of {DRIVE} ticks every run covers" in md
        assert "baseline 189 ticks (Ctrl-C)" in table["coverage"]
    whole = table["whole_drive"]["methods"]["brnn_realtime"]
    assert max(whole["linf"]) > 0.001  # the drive's motion is scored, not the idle start
    assert table["whole_drive"]["notes"]["brnn_realtime"]["fallback_ticks"] == 3
    assert table["notes"]["brnn_realtime"]["fallback_ticks"] == (0 if not interrupt_reset else 3)


@pytest.mark.slow
@pytest.mark.integration
def test_a_live_drive_ended_by_ctrl_c_before_the_baseline_is_saved_whole(tmp_path) -> None:
    """The real chain (emulator, inference, teleop over Zenoh): a person's drive comes in as
    network twists, the run ends, and Ctrl-C (SIGINT to this process) arrives the moment the
    baseline replay is announced, before its stream: the table and figure hold the whole
    drive, and the drive's motion is scored."""
    import os
    import signal
    import threading
    import time

    from fakes.inference import write_checkpoint

    from services.coordinator.clients.live import live
    from services.inference.models import ModelConfig, build_model
    from shared import keys
    from shared.codec import encode
    from shared.messages import Twist
    from shared.transport import ZenohSettings, free_port

    models = tmp_path / "models"
    models.mkdir()
    identity = build_model(ModelConfig("inverse", 7, 50, hidden=8, layers=1)).eval()
    write_checkpoint(models / "inverse.pt", identity, ARM.fingerprint())
    ctx = CliContext(settings=ZenohSettings(connect=(f"tcp/127.0.0.1:{free_port()}",)),
                     workdir=tmp_path)  # fmt: skip
    cli = CliContext(workdir=tmp_path)
    printed = experiments.console.print

    def print_and_interrupt(*args, **kwargs) -> None:  # Ctrl-C when the replay is announced
        printed(*args, **kwargs)
        if args and "replaying the recorded q_d" in str(args[0]):
            os.kill(os.getpid(), signal.SIGINT)

    stop = threading.Event()
    with live(ctx, ["robot_emulator", "inference", "teleop"], models_dir=models) as env:
        env.inference.reload(str(models))
        pub = env.node.session.declare_publisher(keys.teleop_twist(env.robot.robot))

        def drive() -> None:  # a person: slow circles with the deadman held, then lets go
            t0, seq = time.monotonic(), 0
            while not stop.is_set() and (t := time.monotonic() - t0) < 5.0:
                seq += 1
                v = np.array([0, 0, 0, 0.03 * np.cos(t), 0.03 * np.sin(t), 0.0])
                pub.put(encode(Twist(seq=seq, stamp=time.time(), twist=v, deadman=t < 4.5)))
                time.sleep(1 / 30)

        player = threading.Thread(target=drive)
        player.start()
        try:
            experiments.console.print = print_and_interrupt
            out, runs, meta = teleop_run.record_live(
                cli, env, 6.0, True, True, 0.4, log=experiments.console.print
            )
        finally:
            experiments.console.print = printed
            stop.set()
            player.join()
            pub.undeclare()
        save_live(out, runs, {**meta, "models": {}})
    drive_ticks = len(runs["brnn_realtime"].record.actual)
    assert drive_ticks > 400  # ~6 s of the drive
    table = json.loads(out.with_suffix(".json").read_text())
    assert table["whole_drive"]["samples"] == drive_ticks
    assert table["figure"]["samples"] == drive_ticks
    assert Path(out.with_suffix(".png")).stat().st_size > 0
    assert "the whole drive" in out.with_suffix(".md").read_text()
    assert max(table["whole_drive"]["methods"]["brnn_realtime"]["linf"]) > 0.001
    if "baseline" in runs:  # Ctrl-C landed inside the replay: compared over its part only
        assert len(runs["baseline"].record.actual) < drive_ticks
        assert "every run covers" in table["coverage"]
    else:
        assert "whole drive" in table["coverage"]


def test_ctrl_c_while_saving_waits_for_the_save() -> None:
    """The teleop command holds Ctrl-C from the end of the drive through the services'
    shutdown and the save: a SIGINT there is one line, not a lost recording."""
    import os
    import signal
    import time

    done = []
    with teleop_run.ctrl_c_waits("saving what was recorded"):
        os.kill(os.getpid(), signal.SIGINT)
        done.append("saved")
    assert done == ["saved"]
    with pytest.raises(KeyboardInterrupt):  # the usual Ctrl-C again after it
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)
