"""Adding a model kind is one new module plus one registry entry (issue 28): the toy kind of
tests/fakes/toy_kind.py, named in FLEXTRACK_MODEL_KINDS, is listed and trained by `train`,
loaded and filtered and streamed by the inference service, and run as a method by `track`, a
study and the report, with no other file knowing of it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from fakes import toy_kind
from fakes.inference import smooth_trajectory
from fakes.node import FakeNode

from services.coordinator.science.trajectories import GeneratorParams, TrainingSetSpec, generate
from services.inference.feedforward import brnn_filter
from services.inference.kind_registry import KINDS, get_kind
from services.inference.registry import ModelRegistry
from services.inference.service import InferenceConfig, InferenceService
from shared import keys
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import FeedforwardSample, FilterRequest, InfoRequest, StreamSample
from shared.robot_description import load_arm
from shared.transport import free_port

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
ARM = load_arm()
PLUGIN = {"FLEXTRACK_MODEL_KINDS": "fakes.toy_kind"}


@pytest.fixture
def toy_registered():
    """The toy kind in this process's table for the test only (other tests see the tree's)."""
    KINDS[toy_kind.NAME] = toy_kind.KIND
    yield toy_kind.KIND
    KINDS.pop(toy_kind.NAME, None)


def _env() -> dict[str, str]:
    path = os.pathsep.join([str(TESTS), str(REPO), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, **PLUGIN, "PYTHONPATH": path, "COLUMNS": "200"}


def _flextrack(*argv: str, timeout: float = 240) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "services.coordinator", *argv]
    proc = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, f"{argv} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return proc


def _lagging_dataset(root: Path) -> Dataset:
    """A small dataset of a lagging 'arm' (first-order lag of the command, one tick late)."""
    params = GeneratorParams(n_samples=300, hold_s=0.1, ramp_s=0.5)
    spec = TrainingSetSpec(n_random=2, n_sinusoid=4, seed=5, params=params)
    items = [TrajectoryRecord(i.id, i.kind, i.seed) for i in spec.items()]
    ds = Dataset.open_or_create(root, RobotRecord.from_arm(ARM), 100.0, asdict(params), items)
    for item in spec.items():
        q_d = generate(item, ARM, params)
        q = np.empty_like(q_d)
        x = q_d[0].copy()
        for i, u in enumerate(q_d):
            q[i] = x
            x = x + 0.4 * (u - x)
        ds.write(item.id, q_d, q)
    return ds


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """`flextrack train toy` (the coordinator's CLI, the trainer as its child process)."""
    work = tmp_path_factory.mktemp("kinds")
    ds = _lagging_dataset(work / "data")
    models = work / "models"
    proc = _flextrack("train", "toy", "--dataset", str(ds.root), "--out", str(models / "toy.pt"),
                      "--json")  # fmt: skip
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["kind"] == "toy" and (models / "toy.pt").is_file()
    assert summary["test_mse"] < 0.5 * summary["baseline_test_mse"], summary
    return models


def test_train_lists_the_new_kind() -> None:
    kinds = {k["name"]: k for k in json.loads(_flextrack("train", "--list", "--json").stdout)}
    assert set(kinds) >= {"forward", "inverse", "linear", "toy"}
    assert kinds["toy"] | {"summary": ""} == {
        "name": "toy", "role": "inverse", "trainer": "fit", "streamable": True,
        "dtype": "float64", "method": "toy", "title": "Toy lead + feedback",
        "color": "tab:pink", "learned": True, "summary": "",
    }  # fmt: skip


def test_the_service_loads_filters_and_streams_the_new_kind(trained, toy_registered) -> None:
    registry = ModelRegistry(ARM.fingerprint(), ARM.dof)
    report = registry.load(trained)
    assert set(report.models) == {"toy"} and not report.errors
    assert registry.info()["toy"]["lookahead"] == 1
    node = FakeNode()
    svc = InferenceService(node, InferenceConfig(robot="kinds", models_dir=trained), registry)
    info = svc.handle_info(InfoRequest(1, 0.0))  # what the coordinator reads when it connects
    assert {"name": "toy", "role": "inverse", "method": "toy"}.items() <= next(
        k for k in info.kinds if k["name"] == "toy"
    ).items()
    q_d = smooth_trajectory(np.random.default_rng(9), 60)
    want = brnn_filter(registry.get("toy").model, q_d)
    reply = svc.handle_filter(FilterRequest(1, 0.0, q_d, model="toy"))
    np.testing.assert_allclose(reply.feedforward, want, atol=1e-12)
    assert np.abs(want - q_d).max() > 1e-4  # it does something
    key = keys.stream_desired("kinds", "s")
    for t, x in enumerate(q_d):
        msg = StreamSample(seq=t, stamp=0.0, position=x, end=t == len(q_d) - 1, model="toy")
        svc.handle_stream(msg, key)
    out = {m.index: m.feedforward for _, m in node.messages(FeedforwardSample)}
    assert sorted(out) == list(range(len(q_d)))
    np.testing.assert_allclose([out[i] for i in range(len(q_d))], want, atol=1e-12)
    # a stream asking for a kind that is not loaded (or not streamable) gets nothing
    node.outputs.clear()
    svc.handle_stream(
        StreamSample(seq=0, stamp=0.0, position=q_d[0]), keys.stream_desired("kinds", "x")
    )
    assert node.outputs == [] and get_kind("forward").streamable is False


@pytest.mark.integration
def test_track_a_study_and_the_report_run_the_new_kind(trained, tmp_path) -> None:
    work, connect = tmp_path / "work", f"tcp/127.0.0.1:{free_port()}"
    q_d = ARM.home + smooth_trajectory(np.random.default_rng(4), 300, amp=0.2) * 0.5
    np.save(tmp_path / "path.npy", q_d)
    common = ("--workdir", str(work), "--connect", connect)
    run = ("--methods", "baseline,toy", "--models", str(trained), "--json")
    # one set of services for the three commands (each would start its own otherwise)
    _flextrack(*common, "up", "--services", "router,robot_emulator,inference",
               "--models", str(trained))  # fmt: skip
    try:
        path = str(tmp_path / "path.npy")
        track = json.loads(_flextrack(*common, "track", "-t", path, *run).stdout)
        study = json.loads(
            _flextrack(*common, "study", "sinusoid", "--samples", "600", *run).stdout
        )
    finally:
        _flextrack(*common, "down")
    assert set(track["methods"]) == {"baseline", "toy"} == set(study["methods"])
    # the toy's q_f is used: it tracks this lagging arm differently from the baseline
    assert track["methods"]["toy"]["l2"] != track["methods"]["baseline"]["l2"]
    _flextrack(*common, "report", "--studies", "sinusoid")
    tables = json.loads((work / "report" / "tables.json").read_text())
    assert set(tables["studies"]["sinusoid"]["methods"]) == {"baseline", "toy"}
    assert "Toy lead + feedback" in (work / "report" / "tables.md").read_text()
