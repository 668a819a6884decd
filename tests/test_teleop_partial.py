"""A teleop study whose inference dies keeps what it recorded (issue 25): the compensated run
is saved, marked partial, under a name `report` never takes for the whole study, and the
baseline replay is skipped with one line instead of the study ending in a NoReply."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from services.coordinator.cli.experiments import _config, run_named_study
from services.coordinator.clients.live import Live
from services.coordinator.clients.robot import RobotClient
from services.coordinator.results.study_store import load_study
from services.coordinator.runs import teleop as teleop_run
from services.coordinator.runs.teleop import RealtimeRun
from services.coordinator.science.experiments import StudyInterrupted
from services.coordinator.science.realtime import RealtimeRecord
from shared.robot_description import load_arm
from shared.transport import Node

ARM = load_arm()
PARTIAL_STUDY = "teleop_partial"


def _compensated(ticks: int = 120) -> RealtimeRun:
    q_d = ARM.home + np.linspace(0, 0.2, ticks)[:, None] * (np.arange(7) == 3)
    rec = RealtimeRecord()
    for n in range(ticks):
        rec.desired.append(q_d[n]), rec.feedforward.append(q_d[n])
        rec.command.append(q_d[n]), rec.actual.append(q_d[max(n - 2, 0)])
        rec.fallback.append(n > 40), rec.index.append(n)  # inference died at tick 40
    return RealtimeRun(rec, q_d, np.array([]), ended="script",
                       stream_index=np.arange(ticks))  # fmt: skip


def test_a_teleop_study_whose_inference_died_saves_the_compensated_run(
    zenoh_router, tmp_path, monkeypatch
) -> None:
    replays: list[str] = []
    monkeypatch.setattr(teleop_run, "stream_lookahead", lambda env: 24)
    monkeypatch.setattr(teleop_run, "robot_mode", lambda env: True)
    monkeypatch.setattr(teleop_run, "settle", lambda env, q0: None)
    monkeypatch.setattr(teleop_run, "_probed_compensated_run", lambda *a, **k: _compensated())
    monkeypatch.setattr(teleop_run, "run_baseline_replay", lambda *a, **k: replays.append("x"))
    lines: list[str] = []
    monkeypatch.setattr("services.coordinator.cli.experiments.console.print", lines.append)
    ctx = SimpleNamespace(paths=SimpleNamespace(studies=tmp_path / "studies"), rt_priority=0)
    with Node(zenoh_router.settings, robot="partial", service="coordinator") as node:
        env = Live(node, None, RobotClient(node.session, "partial"), None)  # type: ignore[arg-type]
        with pytest.raises(StudyInterrupted) as err:  # nobody serves inference
            run_named_study(ctx, env, "teleop", _config(0.4, "", 0, 0), {"models": "m"})
    assert replays == []  # skipped: no NoReply from the baseline or linear replay
    line = next(x for x in lines if "partial" in str(x))
    assert "inference service stopped answering" in line and "baseline replay skipped" in line
    text = str(err.value)  # the CLI's one line: what stopped, what was kept, where
    assert "\n" not in text and "study teleop stopped" in text and PARTIAL_STUDY in text
    saved = load_study(tmp_path / "studies", PARTIAL_STUDY)
    assert saved is not None and len(saved.desired) == 120 and list(saved.runs) == ["brnn_realtime"]
    assert "inference" in saved.provenance["partial"] and saved.provenance["models"] == "m"
    assert saved.runs["brnn_realtime"].notes["fallback_ticks"] == 79
    assert load_study(tmp_path / "studies", "teleop") is None  # report runs it again


class DiesAfter:
    """An inference client whose service dies after `n` requests."""

    def __init__(self, n: int) -> None:
        from tests.test_experiments_report import ExactInverse

        self.inner, self.left = ExactInverse(), n

    def filter(self, desired, model="inverse"):
        from shared.transport import NoReply

        self.left -= 1
        if self.left < 0:
            raise NoReply("no reply from partial/inference/filter: the query ended after 0.0 s")
        return self.inner.filter(desired, model)


def test_a_lockstep_study_keeps_the_methods_done_when_inference_dies(tmp_path) -> None:
    from services.coordinator.results.study_store import save_study
    from services.coordinator.science.experiments import ExperimentConfig, run_study
    from tests.test_experiments_report import LagRobot

    q_d = ARM.home + 0.2 * np.sin(np.linspace(0, 3, 300))[:, None]
    cfg = ExperimentConfig(methods=("baseline", "linear", "brnn"))
    with pytest.raises(StudyInterrupted, match=r"BRNN.*no reply") as err:
        run_study("sinusoid", "t", q_d, LagRobot(), DiesAfter(1), ARM, cfg)
    partial = err.value.study
    assert list(partial.runs) == ["baseline", "linear"] and partial.name == "sinusoid_partial"
    assert "done: baseline, linear" in str(err.value)
    save_study(partial, tmp_path)
    assert load_study(tmp_path, "sinusoid_partial") is not None
