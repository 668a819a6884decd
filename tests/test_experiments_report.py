"""Studies and report against a numpy robot and an exact-inverse 'model' (no services)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fakes.lockstep import LAG, LagRobot, joint_state

from services.coordinator.results.report import markdown_table, write_report
from services.coordinator.science.experiments import ExperimentConfig, run_study
from services.coordinator.science.methods import lockstep_methods
from shared.messages import FeedforwardResponse, IlcProgress
from shared.robot_description import load_arm

A = LAG  # per-tick lag coefficient of the fake plant (fakes.lockstep.LagRobot)


class ExactInverse:
    """q_f(t) = q_d(t) + (q_d(t) - q_d(t-1)) / A - (q_d(t) - q_d(t-1)): the plant's inverse."""

    def filter(self, desired, model="inverse"):
        d = np.diff(desired, axis=0, prepend=desired[:1])
        # "linear": a deliberately partial inverse, so it must rank between baseline and BRNN
        share = 0.5 if model == "linear" else 1.0
        q_f = desired + share * d * (1 / A - 1)
        return FeedforwardResponse(seq=1, stamp=0.0, feedforward=q_f, model_fingerprint=model)

    def ilc(self, desired, initial=None, max_iterations=50, tolerance=1e-4, progress=None):
        if progress:
            progress(IlcProgress(1, 0.0, "fake", iteration=1, max_iterations=1, error=0.0))
        reply = self.filter(desired)
        reply.error_history = [0.0]
        return reply

    def gradient(self, command, error):  # pragma: no cover - model-free path is default
        raise AssertionError("not used")


@pytest.fixture(scope="module")
def study():
    arm = load_arm()
    t = np.arange(600) / 100.0
    ramp = 0.5 * (1 - np.cos(2 * np.pi * t / t[-1]))
    q_d = arm.home + 0.3 * ramp[:, None] * np.sin(2 * np.pi * 0.3 * t)[:, None]
    cfg = ExperimentConfig(gain=0.3, robot_ilc_iterations=2, limit_iterations=3)
    return run_study("sinusoid", "Unseen sinusoid", q_d, LagRobot(), ExactInverse(), arm, cfg), arm


def test_every_method_runs_and_learned_ones_beat_baseline(study) -> None:
    s, _ = study
    assert list(s.runs) == list(lockstep_methods())
    base = s.runs["baseline"].error.mean_l2
    for m in ("rnn_ilc", "brnn", "limit"):
        assert np.isfinite(s.runs[m].error.mean_l2)
        assert s.runs[m].error.mean_l2 < 0.5 * base, m
    assert s.runs["limit"].notes["robot_trials"] > 1


def test_report_files_and_structure(study, tmp_path) -> None:
    s, arm = study
    doc = write_report([s], tmp_path, arm, {"dataset": "fake", "seed": 0})
    on_disk = json.loads((tmp_path / "tables.json").read_text())
    assert on_disk == json.loads(json.dumps(doc))
    entry = on_disk["studies"]["sinusoid"]["methods"]["brnn"]
    assert len(entry["l2"]) == 7 and len(entry["linf"]) == 7
    assert entry["mean_improvement_pct"] > 50
    assert on_disk["studies"]["sinusoid"]["methods"]["baseline"]["mean_improvement_pct"] == 0
    assert (tmp_path / "fig7_sinusoid.png").stat().st_size > 10_000
    assert "| left_s0 |" in (tmp_path / "tables.md").read_text()
    assert "mean l2 improvement" in markdown_table(s)
    methods = on_disk["studies"]["sinusoid"]["methods"]
    lin = methods["linear"]["mean_improvement_pct"]
    assert 0 < lin < entry["mean_improvement_pct"]
    assert entry["gain_over_linear_pts"] == pytest.approx(entry["mean_improvement_pct"] - lin)
    assert "gain_over_linear_pts" not in methods["limit"]  # not a learned method
    assert "Gain over the linear FIR baseline" in markdown_table(s)
    runs = np.load(tmp_path / "runs.npz")
    assert runs["sinusoid/brnn/actual"].shape == s.desired.shape


def test_a_registered_method_runs_in_studies_and_reports_with_its_title(tmp_path) -> None:
    """Adding a method is one registry entry: the study runs it, the report names it."""
    from services.coordinator.science import methods

    calls = []

    def half_way(x: methods.FeedforwardInputs):
        calls.append(x.feedforward_of("brnn"))  # built on another method's cached q_f
        return x.clamp(0.5 * (x.desired + x.feedforward_of("brnn"))), {"note": 1}

    entry = methods.Method("half_brnn", "Half BRNN + feedback", "tab:pink", half_way)
    methods.register(entry)
    try:
        assert "half_brnn" in methods.lockstep_methods()
        arm = load_arm()
        q_d = np.tile(arm.home, (200, 1)) + 0.1 * np.sin(np.arange(200) / 30.0)[:, None]
        cfg = ExperimentConfig(gain=0.3, methods=("baseline", "brnn", "half_brnn"))
        s = run_study("random", "Some", q_d, LagRobot(), ExactInverse(), arm, cfg)
        assert len(calls) == 1 and s.runs["half_brnn"].notes == {"note": 1}
        base, brnn = s.runs["baseline"].error.mean_l2, s.runs["brnn"].error.mean_l2
        assert brnn < s.runs["half_brnn"].error.mean_l2 < base
        write_report([s], tmp_path, arm, {})
        assert "Half BRNN + feedback l2" in (tmp_path / "tables.md").read_text()
        with pytest.raises(ValueError, match="registered twice"):
            methods.register(entry)
    finally:
        del methods.REGISTRY["half_brnn"]
    with pytest.raises(ValueError, match="unknown method 'half_brnn'"):
        methods.get_method("half_brnn")


def test_study_registry_services_and_figures() -> None:
    from services.coordinator.science.studies import STUDIES, figure_name, services_for

    assert list(STUDIES) == ["sinusoid", "random", "cartesian", "teleop"]
    assert services_for([]) == ["robot_emulator", "inference"]
    assert services_for(["sinusoid", "teleop"]) == ["robot_emulator", "inference", "teleop"]
    assert [figure_name(n, STUDIES[n].units) for n in STUDIES] == [
        "fig7_sinusoid.png",
        "fig7_random.png",
        "fig8_cartesian.png",
        "fig9_teleop.png",
    ]
    assert figure_name("my_file", "rad") == "fig7_my_file.png"
    arm = load_arm()
    assert STUDIES["sinusoid"].desired(arm, 800).shape == (800, 7)
    assert STUDIES["teleop"].realtime and STUDIES["cartesian"].cartesian
    with pytest.raises(ValueError, match="real time"):
        STUDIES["teleop"].desired(arm)


def test_report_names_paths_relative_to_the_work_directory(study, tmp_path) -> None:
    from services.coordinator.context import Workdir

    s, arm = study
    work = Workdir(tmp_path / "work")
    prov = {"models_dir": str(work.models.resolve()), "dataset": str(work.train_dataset)}
    prov["models"] = {"brnn": {"path": str(work.checkpoint("inverse").resolve())}}
    prov["elsewhere"] = "/opt/other/file.npy"
    doc = write_report([s], work.report, arm, prov, relative=work.relative)
    assert doc["provenance"]["models_dir"] == "models"
    assert doc["provenance"]["dataset"] == "data/train"
    assert doc["provenance"]["models"]["brnn"]["path"] == "models/inverse.pt"
    assert doc["provenance"]["elsewhere"] == "/opt/other/file.npy"  # outside: as given
    text = (work.report / "tables.md").read_text() + (work.report / "tables.json").read_text()
    assert str(tmp_path) not in text


class NoisyLagRobot(LagRobot):
    """LagRobot measured through fresh sensor noise: no two runs are the same."""

    def __init__(self, noise: float) -> None:
        super().__init__()
        self.noise, self.rng = noise, np.random.default_rng(4)

    def step(self, command):
        state = super().step(command)
        return joint_state(state.position + self.noise * self.rng.standard_normal(7), command)


def test_noise_floor_and_each_methods_share_of_the_learnable_error(tmp_path) -> None:
    """The baseline played twice gives the floor; the exact inverse removes nearly all of the
    learnable error, the half inverse about half of it, the baseline none."""
    arm = load_arm()
    t = np.arange(600) / 100.0
    q_d = arm.home + 0.3 * (0.5 - 0.5 * np.cos(2 * np.pi * t / t[-1]))[:, None]
    cfg = ExperimentConfig(gain=0.3, methods=("baseline", "linear", "brnn"))
    s = run_study("sinusoid", "Noisy", q_d, NoisyLagRobot(2e-3), ExactInverse(), arm, cfg)
    expected = 2e-3 * np.sqrt(600)  # l2 of one run's noise
    np.testing.assert_allclose(s.floor.l2, expected, rtol=0.15)
    table = json.loads(json.dumps(write_report([s], tmp_path, arm, {})))["studies"]["sinusoid"]
    shares = {m: e["learnable_share_pct"] for m, e in table["methods"].items()}
    assert shares["baseline"] == 0 and shares["brnn"] > 85 and 20 < shares["linear"] < 80
    assert (
        table["noise_floor"]["ceiling_improvement_pct"]
        > table["methods"]["brnn"]["mean_improvement_pct"]
    )
    md = (tmp_path / "tables.md").read_text()
    assert "noise floor l2" in md and "share of the learnable error" in md
    quiet = run_study(
        "x", "X", q_d, LagRobot(), ExactInverse(), arm, ExperimentConfig(noise_floor=False)
    )
    assert quiet.floor is None
