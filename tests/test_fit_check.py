"""Knowing that the models no longer fit (issue 29): the statistic on the real plant in this
process (a linear filter fitted on the nominal arm, then runs on the nominal arm and on one with
a 2 kg payload), the bounds of the service's fit query, the coordinator's line and status file,
and `flextrack track` on a heavy-payload emulator over Zenoh."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from fakes.node import FakeNode

from services.coordinator.runs.fit_check import check_runs, load_status, status_rows
from services.coordinator.science import trajectories as tj
from services.coordinator.science.control import track
from services.coordinator.science.studies import STUDIES
from services.inference.fit_check import (
    CALIBRATION,
    DIFFICULTY_BOUNDS,
    REFERENCE_SPEED,
    Calibration,
    Promise,
    allowance,
    check_fit,
    check_run,
    run_speed,
    threshold_for,
)
from services.inference.linear import fit_linear
from services.inference.models import (
    ModelConfig,
    _meta_from_dict,
    _meta_to_dict,
    save_checkpoint,
)
from services.inference.registry import ModelRegistry
from services.inference.service import InferenceConfig, InferenceService
from services.robot_emulator.config import plant_config
from services.robot_emulator.sea_arm import SeaArm
from shared.codec import DecodeError, decode, encode
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import FitReply, FitRequest, ModelInfo
from shared.robot_description import load_arm
from shared.transport import RequestRejected, free_port

REPO = Path(__file__).resolve().parents[1]
ARM = load_arm()
SAMPLES = 600  # 6 s runs: enough for the statistic (fit_check.MIN_SAMPLES is 2 s)


def _clamp(u: np.ndarray) -> np.ndarray:
    return np.clip(u, ARM.lower, ARM.upper)


def _tracked(sim: SeaArm, q_d: np.ndarray):
    """One run of the paper's law (baseline q_f = q_d) on the in-process plant."""
    sim.reset(q_d[0])
    return track(lambda c: sim.tick(_clamp(c))[0], q_d, q_d, 0.4, initial=sim.true_state[0])


@pytest.fixture(scope="module")
def nominal_models(tmp_path_factory) -> Path:
    """linear.pt fitted on 6 short open-loop runs of the nominal `baxter` plant (seconds)."""
    root = tmp_path_factory.mktemp("fit")
    params = tj.GeneratorParams(n_samples=SAMPLES, ramp_s=1.0, hold_s=0.2)
    spec = tj.TrainingSetSpec(n_random=2, n_sinusoid=4, seed=3, params=params)
    items = spec.items()
    records = [TrajectoryRecord(i.id, i.kind, i.seed) for i in items]
    ds = Dataset.open_or_create(root / "data", RobotRecord.from_arm(ARM), 100.0,
                                asdict(params), records)  # fmt: skip
    with SeaArm(plant_config("baxter", seed=1), ARM) as sim:
        for item in items:
            q_d = tj.generate(item, ARM, params)
            sim.reset(q_d[0])
            ds.write(item.id, q_d, sim.run(_clamp(q_d))[0])
    model, meta = fit_linear(ds, window=20, memory_s=())
    save_checkpoint(root / "models" / "linear.pt", model, meta)
    shutil.rmtree(root / "data")
    return root / "models"


@pytest.fixture(scope="module")
def registry(nominal_models) -> ModelRegistry:
    reg = ModelRegistry(ARM.fingerprint(), ARM.dof)
    assert set(reg.load(nominal_models).models) == {"linear"}
    return reg


def _ratios(registry: ModelRegistry, **plant) -> dict[str, float]:
    m = registry.get("linear")
    out = {}
    with SeaArm(plant_config("baxter", seed=2, **plant), ARM) as sim:
        for study in ("sinusoid", "random"):
            run = _tracked(sim, STUDIES.get_or_fail(study).desired(ARM, SAMPLES))
            fit = check_fit(m.model, Promise.of(m.meta), run.command, run.actual)
            out[study] = fit.ratio
    return out


def test_a_payload_arm_trips_the_check_and_the_nominal_arm_does_not(registry) -> None:
    nominal = _ratios(registry)
    heavy = _ratios(registry, payload_kg=2.0)
    limit = threshold_for("linear")
    assert max(nominal.values()) < limit < min(heavy.values()), (nominal, heavy)
    assert min(heavy.values()) > 2 * max(nominal.values())


def test_the_promise_is_per_joint_and_old_checkpoints_have_one_figure(registry) -> None:
    meta = registry.get("linear").meta
    assert len(meta.test_mse_per_joint) == 7
    assert np.mean(meta.test_mse_per_joint) == pytest.approx(meta.test_mse, rel=1e-9)
    old = _meta_to_dict(meta)
    del old["test_mse_per_joint"]  # a checkpoint written before the field
    promise = Promise.of(_meta_from_dict(old))
    assert promise.per_joint == () and promise.usable
    np.testing.assert_allclose(promise.joints(7), meta.test_mse)
    assert not Promise(float("nan")).usable


class _EchoForward(torch.nn.Module):
    """A forward model whose prediction is the command itself (no parameters): on a run whose
    measured q is the command plus a constant offset per joint its MSE is offset^2, exactly."""

    config = ModelConfig("forward", 7, 2, hidden=1, layers=1, dropout=0.0, memory_s=())

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return window[:, -1, :]


def _run(ratios: np.ndarray, promise: np.ndarray, amplitude: float = 0.3, hz: float = 0.2):
    """(q_c, q) of 25 s: every joint a sine, q = q_c + offsets whose MSE is ratios x promise."""
    t = np.arange(2500)[:, None] / 100.0
    command = amplitude * np.sin(2 * np.pi * hz * t + np.arange(7))
    return command, command + np.sqrt(np.asarray(ratios) * promise)


PROMISE = np.array([1.0, 2.0, 3.0, 3.0, 2.0, 2.0, 1.0]) * 1e-4


def test_the_figure_is_the_worst_joint_over_its_allowance() -> None:
    promise, model = Promise(float(PROMISE.mean()), tuple(PROMISE)), _EchoForward()
    command, _ = _run(np.ones(7), PROMISE)
    allowed = allowance("forward", run_speed(command, 100.0))
    nominal = np.full(7, 0.8 * allowed)  # every joint inside what nominal runs reach
    changed = nominal.copy()
    changed[4] = 2.0 * allowed  # one wrist twice over, the rest as nominal
    fits = {}
    for name, ratios in (("nominal", nominal), ("changed", changed)):
        fit = check_fit(model, promise, *_run(ratios, PROMISE))
        np.testing.assert_allclose(fit.joint_ratios, ratios, rtol=1e-6)
        assert fit.allowance == pytest.approx(allowed)
        assert fit.ratio == pytest.approx(ratios.max() / allowed, rel=1e-6)
        fits[name] = fit
    assert fits["nominal"].fits and fits["nominal"].ratio == pytest.approx(0.8)
    bad = fits["changed"]
    assert not bad.fits and bad.ratio == pytest.approx(2.0) and bad.worst_joint == 4
    assert bad.mean_ratio / allowed < bad.threshold  # the mean over joints: averaged away
    assert bad.worst_ratio == pytest.approx(changed[4])
    entry = bad.to_dict(tuple(ARM.joint_names))
    assert entry["joint"] == ARM.joint_names[4] and entry["worst_joint"] == 4
    assert entry["statistic"] == "worst-joint/allowance" and entry["fits"] is False


def test_a_faster_path_is_allowed_more_error_and_the_allowance_is_bounded() -> None:
    cal = Calibration(2.0, 1.5)
    assert cal.allowance(REFERENCE_SPEED) == pytest.approx(1.5)
    assert cal.allowance(REFERENCE_SPEED + 0.3) == pytest.approx(1.5 * np.exp(0.6))
    assert cal.allowance(0.0) < 1.5 < cal.allowance(0.5)
    lo, hi = DIFFICULTY_BOUNDS
    assert cal.allowance(1e6) == pytest.approx(1.5 * hi)  # bounded both ways
    assert cal.allowance(-1e6) == pytest.approx(1.5 * lo)
    assert set(CALIBRATION) == {"forward", "inverse", "linear"}
    assert allowance("some-other-kind", 0.1) == allowance("some-other-kind", 2.0)
    promise, model = Promise(float(PROMISE.mean()), tuple(PROMISE)), _EchoForward()
    ratios = np.full(7, 3.0)
    slow = check_fit(model, promise, *_run(ratios, PROMISE, amplitude=0.1, hz=0.1))
    quick = check_fit(model, promise, *_run(ratios, PROMISE, amplitude=0.6, hz=0.4))
    assert slow.worst_ratio == pytest.approx(quick.worst_ratio, rel=1e-6)
    assert slow.speed < REFERENCE_SPEED < quick.speed and slow.ratio > quick.ratio


def test_the_run_speed_is_the_rms_joint_speed() -> None:
    t = np.arange(5000)[:, None] / 100.0
    q = 0.5 * np.sin(2 * np.pi * 0.1 * t) * np.ones((1, 7))  # rms speed 0.5 w / sqrt(2)
    rms = 0.5 * 2 * np.pi * 0.1 / np.sqrt(2)
    assert run_speed(q, 100.0) == pytest.approx(rms, rel=0.01)
    assert run_speed(np.zeros((300, 7)), 100.0) == 0.0
    noisy = q + np.random.default_rng(0).normal(0, 5e-4, q.shape)  # the sensor's noise
    assert run_speed(noisy, 100.0) == pytest.approx(rms, rel=0.03)


def test_runs_it_cannot_judge_are_refused_in_one_line() -> None:
    good = np.zeros((300, 7))
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        check_run(good[:, :6], good, 7)
    with pytest.raises(ValueError, match="NaN or inf"):
        check_run(good, np.where(np.eye(300, 7) > 0, np.inf, 0.0), 7)
    with pytest.raises(ValueError, match="not one run"):
        check_run(good, good[:-1], 7)
    with pytest.raises(ValueError, match="real numbers"):
        check_run(good.astype(complex), good, 7)


def _service(registry: ModelRegistry, **cfg) -> InferenceService:
    config = InferenceConfig(robot="fit", models_dir=Path("."), **cfg)
    return InferenceService(FakeNode(), config, registry)


def test_the_fit_query_answers_and_refuses_out_of_bounds_requests(registry) -> None:
    svc = _service(registry, max_fit_samples=1000, max_fit_work=1000)
    q_d = STUDIES.get_or_fail("sinusoid").desired(ARM, SAMPLES)
    with SeaArm(plant_config("baxter", seed=4), ARM) as sim:
        run = _tracked(sim, q_d)
    raw = encode(FitRequest(1, 0.0, run.command, run.actual))
    reply = svc.handle_fit(decode(raw, FitRequest, {"J": 7}))
    assert set(reply.fits) == {"linear"} and reply.fits["linear"]["fits"]
    assert reply.fits["linear"]["fingerprint"] == registry.get("linear").fingerprint
    asked = svc.handle_fit(FitRequest(2, 0.0, run.command, run.actual, models=["forward"]))
    assert asked.fits == {} and "no 'forward' model loaded" in asked.skipped["forward"]
    decode(encode(reply), FitReply)
    bad = {
        "at most 1000 samples": FitRequest(3, 0.0, np.zeros((1001, 7)), np.zeros((1001, 7))),
        "too short": FitRequest(4, 0.0, run.command[:100], run.actual[:100]),
        "unknown model": FitRequest(5, 0.0, run.command, run.actual, models=["nope"]),
        "at most 16 models": FitRequest(6, 0.0, run.command, run.actual, models=["linear"] * 17),
        "2 models is over": FitRequest(
            10, 0.0, run.command, run.actual, models=["linear", "inverse"]
        ),
        "threshold must be": FitRequest(7, 0.0, run.command, run.actual, threshold=0.5),
    }
    for why, req in bad.items():
        with pytest.raises(RequestRejected, match=why):
            svc.handle_fit(req)
    nan = run.actual.copy()
    nan[5, 2] = np.nan
    with pytest.raises(DecodeError, match="NaN"):
        decode(encode(FitRequest(8, 0.0, run.command, nan)), FitRequest, {"J": 7})
    with pytest.raises(DecodeError, match="N="):  # command and measured of different lengths
        decode(encode(FitRequest(9, 0.0, run.command, run.actual[:-1])), FitRequest, {"J": 7})


class _Inference:
    """A stand-in for the inference client: a fixed ratio per model, or an exception."""

    def __init__(self, ratios: dict[str, float] | Exception) -> None:
        self.ratios = ratios

    def info(self) -> ModelInfo:
        names = ["forward"] if isinstance(self.ratios, Exception) else list(self.ratios)
        return ModelInfo(1, 0.0, models={m: {} for m in names})

    def fit(self, command: np.ndarray, measured: np.ndarray, models: tuple[str, ...]) -> FitReply:
        if isinstance(self.ratios, Exception):
            raise self.ratios
        fits = {m: {"ratio": r, "threshold": 2.0, "fingerprint": "f" + m, "joint": "left_w0"}
                for m, r in self.ratios.items() if m in models}  # fmt: skip
        return FitReply(1, 0.0, fits=fits)


def test_the_coordinator_prints_one_line_and_keeps_the_latest_verdict(tmp_path) -> None:
    path, lines = tmp_path / "fit_status.json", []
    runs = {"baseline": (np.zeros((5, 7)), np.zeros((5, 7))), "brnn": (None, None)}
    got = check_runs(_Inference({"inverse": 3.4, "linear": 0.7}), "baxter", runs, path,
                     "study sinusoid", lines.append)  # fmt: skip
    assert not got["inverse"].fits and got["linear"].fits and got["inverse"].runs == 2
    assert lines == [
        "model inverse no longer fits robot baxter: its prediction error on joint left_w0 is "
        "3.4x the most nominal runs of that speed reach (threshold 2; study sinusoid, 2 of 2 "
        "runs over) — run `flextrack adapt`"
    ]
    check_runs(_Inference({"linear": 0.5}), "baxter-2", runs, path, "track a.npy", lines.append)
    assert lines[-1].startswith("fit check: the models fit robot baxter-2 (linear 0.50x (left_w0)")
    status = load_status(path)
    assert set(status) == {"baxter", "baxter-2"} and status["baxter"]["inverse"]["fits"] is False
    rows = status_rows(path)
    assert rows[0][:5] == ("baxter", "inverse", "no longer fits", "3.40x", "2")
    assert rows[0][7] == "left_w0"  # the worst joint
    # a check that fails says so and leaves the run (and the saved verdicts) alone
    err = TimeoutError("no reply from flextrack/baxter/inference/fit")
    assert check_runs(_Inference(err), "baxter", runs, path, "track b.npy", lines.append) is None
    assert lines[-1].startswith("fit check unavailable (baseline: TimeoutError: no reply")
    assert load_status(path) == status
    path.write_text("{not json")
    assert status_rows(path) == []  # a damaged status file is no verdict, not a crash


def _flextrack(*argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "250"}
    cmd = [sys.executable, "-m", "services.coordinator", *argv]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, f"{argv} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return proc


@pytest.mark.slow  # 44 s on the loaded 2-core host: three services start, torch twice
@pytest.mark.integration
def test_track_on_a_heavy_payload_emulator_flags_the_model(nominal_models, tmp_path) -> None:
    """`flextrack --variant payload-2kg track` (embedded router, emulator and inference service
    on a free port): the line on stderr, the verdict in `flextrack status`."""
    path = tmp_path / "path.npy"
    np.save(path, STUDIES.get_or_fail("random").desired(ARM, SAMPLES))
    common = ("--workdir", str(tmp_path / "work"), "--connect", f"tcp/127.0.0.1:{free_port()}")
    proc = _flextrack(*common, "--variant", "payload-2kg", "track", "-t", str(path),
                      "--methods", "baseline", "--models", str(nominal_models))  # fmt: skip
    line = next((x for x in proc.stderr.splitlines() if "no longer fits" in x), "")
    head = "model linear no longer fits robot baxter: its prediction error on joint "
    assert line.startswith(head), proc.stderr[-3000:]
    ratio = float(line.split(" is ")[1].split("x")[0])
    assert ratio > threshold_for("linear")
    saved = json.loads((tmp_path / "work" / "fit_status.json").read_text())
    verdict = saved["robots"]["baxter"]["linear"]
    assert verdict["source"] == "track path.npy" and verdict["fits"] is False
    assert f"{verdict['ratio']:.1f}" == f"{ratio:.1f}"
    status = _flextrack(*common, "status")
    text = status.stdout + status.stderr
    assert "model fit" in text and "no longer fits" in text and f"{verdict['ratio']:.2f}x" in text


def test_a_teleop_drive_is_checked_without_its_held_rows(tmp_path) -> None:
    """The teleop hook (runs/teleop.py fit_check_drive): the drive's commanded and measured
    joints, minus the rows where the robot held on a stop, are checked and recorded."""
    from types import SimpleNamespace

    from services.coordinator.context import CliContext
    from services.coordinator.runs.teleop import fit_check_drive
    from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun

    seen: list[int] = []

    class Checked(_Inference):
        def fit(self, command, measured, models):
            seen.append(len(command))
            return super().fit(command, measured, models)

    record = RealtimeRecord()
    for i in range(6):
        record.command.append(np.full(7, i, float))
        record.actual.append(np.full(7, i, float))
        record.stopped.append(i in (2, 3))  # the operator let go for two ticks
    run = RealtimeRun(record, np.zeros((6, 7)), np.zeros(0))
    cli, lines = CliContext(workdir=tmp_path), []
    env = SimpleNamespace(inference=Checked({"inverse": 2.6}))
    fit_check_drive(cli, env, run, "brnn_realtime", "live teleop", lines.append)
    assert seen == [4] and "no longer fits robot baxter" in lines[-1] and "live teleop" in lines[-1]
    assert load_status(cli.paths.fit_status)["baxter"]["inverse"]["fits"] is False
