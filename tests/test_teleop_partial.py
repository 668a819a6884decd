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
from services.coordinator.context import CliContext
from services.coordinator.results.live_teleop import save_live
from services.coordinator.results.study_store import load_study
from services.coordinator.runs import teleop as teleop_run
from services.coordinator.science.experiments import StudyInterrupted
from services.coordinator.science.realtime import FAULTED, RealtimeRecord, RealtimeRun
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
    ctx = CliContext(workdir=tmp_path)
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


FAULT = "robot 'partial' faulted: robot reports an e-stop (state flags 0x4); it refuses commands"


def _faulted(run: RealtimeRun) -> RealtimeRun:
    run.ended, run.fault = FAULTED, FAULT
    return run


@pytest.mark.parametrize("where", ["compensated", "baseline"])
def test_a_teleop_study_the_robot_faulted_in_keeps_the_compensated_run(
    zenoh_router, tmp_path, monkeypatch, where
) -> None:
    """The robot faults during the compensated run (its ticks up to there are the run), or
    during the baseline replay: the study stops in one line with the robot's reason, no
    further replay runs, and the compensated run is saved as teleop_partial."""
    replays: list[str] = []

    def replay(*_a, **_k) -> RealtimeRun:
        replays.append("baseline")
        return _faulted(_compensated(30))

    compensated = _faulted(_compensated(80)) if where == "compensated" else _compensated()
    monkeypatch.setattr(teleop_run, "stream_lookahead", lambda env: 24)
    monkeypatch.setattr(teleop_run, "robot_mode", lambda env: True)
    monkeypatch.setattr(teleop_run, "settle", lambda env, q0: None)
    monkeypatch.setattr(teleop_run, "inference_gone", lambda env: None)
    monkeypatch.setattr(teleop_run, "_probed_compensated_run", lambda *a, **k: compensated)
    monkeypatch.setattr(teleop_run, "run_baseline_replay", replay)
    monkeypatch.setattr("services.coordinator.cli.experiments.console.print", lambda *a: None)
    ctx = CliContext(workdir=tmp_path)
    with Node(zenoh_router.settings, robot="partial", service="coordinator") as node:
        robot = SimpleNamespace(robot="partial", reset=lambda q: None)
        env = Live(node, None, robot, None)  # type: ignore[arg-type]
        with pytest.raises(StudyInterrupted) as err:
            run_named_study(ctx, env, "teleop", _config(0.4, "", 0, 0), {"models": "m"})
    assert replays == ([] if where == "compensated" else ["baseline"])  # none after the fault
    text = str(err.value)
    assert "\n" not in text and "faulted: robot reports an e-stop" in text and PARTIAL_STUDY in text
    saved = load_study(tmp_path / "studies", PARTIAL_STUDY)
    ticks = 80 if where == "compensated" else 120
    assert saved is not None and list(saved.runs) == ["brnn_realtime"]
    assert len(saved.desired) == ticks and "faulted" in saved.provenance["partial"]


@pytest.mark.parametrize("where", ["drive", "replay"])
def test_a_live_drive_the_robot_faulted_in_is_saved_with_one_line(tmp_path, monkeypatch, where):
    """Live teleop: a fault during the drive ends it (no replays); one during the baseline
    replay ends the replays (the linear one is not started). Either way one line says why,
    and what was recorded is saved (.npz, table, figure)."""
    from services.coordinator.cli import experiments as cli_exp

    drive = _faulted(_compensated(90)) if where == "drive" else _compensated()
    replays: list[str] = []

    def replay(*_a, feedforward=None, **_k) -> RealtimeRun:
        replays.append("linear" if feedforward is not None else "baseline")
        return _faulted(_compensated(50))

    monkeypatch.setattr(teleop_run, "stream_lookahead", lambda env: 24)
    monkeypatch.setattr(teleop_run, "settle", lambda env, q0: None)
    monkeypatch.setattr(teleop_run, "run_compensated", lambda *a, **k: drive)
    monkeypatch.setattr(teleop_run, "run_baseline_replay", replay)
    lines: list[str] = []
    monkeypatch.setattr(cli_exp.console, "print", lambda *a, **k: lines.append(str(a[0])))
    inference = SimpleNamespace(info=lambda: SimpleNamespace(models={"linear": {}}),
                                filter=lambda q, model: SimpleNamespace(feedforward=q))  # fmt: skip
    env = SimpleNamespace(robot=SimpleNamespace(reset=lambda q: None), inference=inference)
    cli = CliContext(workdir=tmp_path)
    out, runs, meta = teleop_run.record_live(
        cli, env, 60.0, True, True, 0.4, log=cli_exp.console.print
    )
    assert replays == ([] if where == "drive" else ["baseline"])
    said = [x for x in lines if FAULT in x]
    assert len(said) == 1 and "\n" not in said[0], lines
    save_live(out, runs, meta)
    saved = np.load(out.with_suffix(".npz"))
    assert len(saved["actual"]) == (90 if where == "drive" else 120)
    assert out.with_suffix(".md").exists() and out.with_suffix(".json").exists()
