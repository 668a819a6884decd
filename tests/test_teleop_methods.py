"""Table IV's runs come from the method registry (`Method.realtime`): a new replay method is
one entry, and the scripted study and the live session both run it. The runs' loops are
replaced by recorded ones (no Zenoh: the loops have their own tests)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from services.coordinator.context import CliContext
from services.coordinator.runs import teleop as teleop_run
from services.coordinator.science.methods import REGISTRY, REPLAY, Method, RealtimePlay
from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun
from services.coordinator.science.teleop import FLOOR_REPEAT
from shared.robot_description import load_arm

ARM = load_arm()
TOY = Method("toy_fir", "Toy FIR + feedback", "tab:brown", None,
             realtime=RealtimePlay(REPLAY, model="toy"))  # fmt: skip


def _run(ticks: int, offset: float = 0.0) -> RealtimeRun:
    q_d = ARM.home + np.linspace(0, 0.2, ticks)[:, None] * (np.arange(7) == 3)
    rec = RealtimeRecord()
    for n in range(ticks):
        rec.desired.append(q_d[n]), rec.feedforward.append(q_d[n] + offset)
        rec.command.append(q_d[n]), rec.actual.append(q_d[max(n - 2, 0)])
        rec.fallback.append(False), rec.index.append(n)
    return RealtimeRun(rec, q_d, np.array([]), ended="script", stream_index=np.arange(ticks))


@pytest.fixture
def toy_method(monkeypatch) -> list[str]:
    """The toy replay method registered; inference has its model; the replays it ran, by
    the q_f they were given ("q_d" for none)."""
    monkeypatch.setitem(REGISTRY, TOY.name, TOY)
    replays: list[str] = []

    def replay(env, stream, gain, lookahead, slack=5, feedforward=None, stream_index=None):
        replays.append("q_d" if feedforward is None else f"+{feedforward[0, 0] - stream[0, 0]:g}")
        return _run(len(stream))

    monkeypatch.setattr(teleop_run, "run_baseline_replay", replay)
    monkeypatch.setattr(teleop_run, "stream_lookahead", lambda env: 24)
    monkeypatch.setattr(teleop_run, "robot_mode", lambda env: True)
    monkeypatch.setattr(teleop_run, "settle", lambda env, q0: None)
    monkeypatch.setattr(teleop_run, "inference_gone", lambda env: None)
    return replays


def _env(models: dict) -> SimpleNamespace:
    inference = SimpleNamespace(
        info=lambda: SimpleNamespace(models=models),
        filter=lambda q, model: SimpleNamespace(feedforward=q + 1.0),
    )
    return SimpleNamespace(robot=SimpleNamespace(reset=lambda q: None), inference=inference)


def test_the_scripted_study_runs_every_realtime_method(toy_method, monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(teleop_run, "_probed_compensated_run", lambda *a, **k: _run(120))
    lines: list[str] = []
    ctx = CliContext(workdir=tmp_path)
    study = teleop_run.run_teleop_study(ctx, _env({"toy": {}}), 0.4, lines.append, slack=5)
    # baseline and its floor (q_f = q_d), the toy's replay (its model's q_f); no linear model
    assert toy_method == ["q_d", "q_d", "+1"]
    assert list(study.runs) == ["baseline", "toy_fir", "brnn_realtime"]
    assert study.floor is not None and FLOOR_REPEAT not in study.runs
    assert any("Toy FIR" in x for x in lines)


def test_the_live_session_replays_every_realtime_method(toy_method, monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(teleop_run, "run_compensated", lambda *a, **k: _run(90))
    cli = CliContext(workdir=tmp_path)
    env = _env({"toy": {}, "linear": {}})
    _, runs, _ = teleop_run.record_live(cli, env, 60.0, True, True, 0.4, log=lambda _: None)
    assert toy_method == ["q_d", "+1", "+1"]  # baseline, linear, toy: no floor live
    assert list(runs) == ["brnn_realtime", "baseline", "linear", "toy_fir"]
