"""Data checked on read (issue 25): a resumed collection re-collects a damaged file and says
which; the trainer refuses a tampered dataset in one line naming the file and the problem; a
full disk is found before the work; a killed checkpoint save leaves nothing behind."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
from fakes.lockstep import CollectRobot as FakeRobot

from services.coordinator.runs.collect import collect
from services.inference.models import ModelConfig, build_model, save_checkpoint
from services.inference.train import check_dataset
from shared import dataset as dataset_mod
from shared.dataset import Dataset, DatasetError, DiskFull
from tests.test_dataset import ARM, _check_complete, _create

REPO = Path(__file__).resolve().parents[1]
NAMES = tuple(ARM.joint_names)


def _collected(tmp_path: Path) -> tuple[Dataset, dict]:
    ds, q_d = _create(tmp_path / "ds")
    collect(ds, q_d, [FakeRobot("a")], progress=False)
    return ds, q_d


def _tamper(ds: Dataset, tid: str, how: str) -> Path:
    path = ds.root / "trajectories" / f"{tid}.npz"
    if how == "truncated":
        path.write_bytes(path.read_bytes()[:300])
    elif how == "bad_crc":
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0xFF  # inside q's stored (uncompressed) bytes
        path.write_bytes(bytes(raw))
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        if how == "shape":
            arrays["q"] = arrays["q"][:, :6]
        elif how == "dtype":
            arrays["q"] = arrays["q"].astype(np.float32)
        elif how == "nan":
            arrays["q"][5, 2] = np.nan
        elif how == "no_flags":
            del arrays["flags"]
        np.savez(path, **arrays)
    return path


PROBLEMS = {
    "truncated": "does not open",
    "bad_crc": "does not open",
    "shape": "q has shape (300, 6), meta.json names 7 joints",
    "dtype": "q is float32, not float64",
    "nan": "q contains NaN/inf",
    "no_flags": "has no flags",
}


@pytest.mark.parametrize("how", sorted(PROBLEMS))
def test_resume_recollects_a_damaged_file_and_says_which(tmp_path, how: str) -> None:
    ds, q_d = _collected(tmp_path)
    path = _tamper(ds, "sinusoid-0002", how)
    again = FakeRobot("again")
    report = collect(Dataset.open(ds.root), q_d, [again], progress=False)
    assert report.written == ["sinusoid-0002"] and len(again.calls) == 1
    (where, why), = report.damaged  # fmt: skip
    assert where == str(path) and PROBLEMS[how] in why
    assert (path.parent / (path.name + ".damaged")).exists()  # kept aside, out of the dataset
    (path.parent / (path.name + ".damaged")).unlink()
    _check_complete(ds, q_d)


@pytest.mark.parametrize("how", sorted(PROBLEMS))
def test_training_refuses_a_tampered_file_in_one_line(tmp_path, how: str) -> None:
    ds, _ = _collected(tmp_path)
    path = _tamper(ds, "random-0001", how)
    with pytest.raises(DatasetError) as err:
        check_dataset(Dataset.open(ds.root), NAMES)
    text = str(err.value)
    assert str(path) in text and PROBLEMS[how] in text and "\n" not in text
    with pytest.raises(DatasetError, match=str(path)):  # and the loader says the same
        Dataset.open(ds.root).load_arrays()


def test_training_refuses_a_meta_json_that_disagrees_with_the_arm_or_itself(tmp_path) -> None:
    ds, _ = _collected(tmp_path)
    meta_path = ds.root / "meta.json"
    meta = json.loads(meta_path.read_text())
    renamed = {**meta, "robot": {**meta["robot"], "joint_names": ["a", *NAMES[1:]]}}
    meta_path.write_text(json.dumps(renamed))
    with pytest.raises(DatasetError, match=r"names joints .* this arm's are"):
        check_dataset(Dataset.open(ds.root), NAMES)
    short = {**meta, "robot": {**meta["robot"], "joint_names": list(NAMES[:6])}}
    meta_path.write_text(json.dumps(short))
    with pytest.raises(DatasetError, match="6 joint names but 7 lower"):
        Dataset.open(ds.root)


def test_the_train_command_says_what_is_wrong_in_one_line(tmp_path) -> None:
    ds, _ = _collected(tmp_path)
    path = _tamper(ds, "random-0001", "truncated")
    proc = subprocess.run(
        [sys.executable, "-m", "services.inference.train", "forward", "--dataset", str(ds.root),
         "--iterations", "1", "--out", str(tmp_path / "m.pt")],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    errors = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(errors) == 1 and str(path) in errors[0] and "does not open" in errors[0], errors
    assert not (tmp_path / "m.pt").exists()


Usage = namedtuple("Usage", "total used free")


def test_a_full_disk_is_found_before_the_work_and_before_a_save(tmp_path, monkeypatch) -> None:
    ds, q_d = _create(tmp_path / "ds")
    monkeypatch.setattr(dataset_mod.shutil, "disk_usage", lambda _p: Usage(10**9, 10**9, 10**6))
    with pytest.raises(DiskFull, match="1 MB free on the filesystem of"):
        dataset_mod.ensure_free_space(tmp_path / "not" / "yet", 0, "collecting 12 trajectories")
    with pytest.raises(DiskFull, match="writing trajectory random-0000"):
        ds.write("random-0000", q_d["random-0000"], q_d["random-0000"])
    assert ds.completed() == [] and not list((ds.root / "trajectories").glob("*.tmp"))
    model = build_model(ModelConfig("forward", 7, 10, hidden=4, layers=1))
    with pytest.raises(DiskFull, match="saving checkpoint"):
        save_checkpoint(tmp_path / "m.pt", model, _meta(model))
    assert not list(tmp_path.glob("m.pt*"))
    monkeypatch.undo()
    dataset_mod.ensure_free_space(tmp_path, 0, "anything")  # this disk has room


def _meta(model):
    from services.inference.models import CheckpointMeta

    return CheckpointMeta(
        config=model.config, joint_names=NAMES, arm_fingerprint=ARM.fingerprint(),
        dataset_fingerprint="d", train_mse=0.0, test_mse=0.0, iterations=0,
    )  # fmt: skip


def test_a_killed_checkpoint_save_leaves_no_temporary_behind(tmp_path) -> None:
    model = build_model(ModelConfig("forward", 7, 10, hidden=4, layers=1))
    (tmp_path / "forward.pt.k2j4.tmp").write_bytes(b"half a checkpoint")  # kill -9 mid-save
    (tmp_path / "inverse.pt.x7.tmp").write_bytes(b"another save, maybe running")
    save_checkpoint(tmp_path / "forward.pt", model, _meta(model))
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["forward.pt", "inverse.pt.x7.tmp"]  # only this checkpoint's are its own


def test_an_emulator_that_dies_mid_request_is_reported_as_gone_at_once(tmp_path) -> None:
    """Its query ends without a reply in about a second; collect says the endpoint is gone
    (its token went with it), not "no reply within 600 s"."""
    import time

    ds, q_d = _create(tmp_path / "ds")
    gone = {"dead": False}

    class Dies(FakeRobot):
        def run_trajectory(self, command, start=None, reset=True):
            if len(self.calls) >= 1:
                gone["dead"] = True
                raise TimeoutError("no reply from x/robot/trajectory within 600.0 s")
            return super().run_trajectory(command, start, reset)

    t0 = time.monotonic()
    report = collect(ds, q_d, [Dies("dying")], progress=False, max_endpoint_failures=1,
                     alive=lambda _r: not gone["dead"])  # fmt: skip
    assert time.monotonic() - t0 < 5
    why = report.failures[0].error
    assert why.startswith("EndpointLost: endpoint no longer announced") and "died" in why
    assert report.retired == ["dying"]
