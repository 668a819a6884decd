"""Training child processes: several at once, one progress bar each, failures in one line."""

from __future__ import annotations

import pytest

from services.coordinator.runs.training import TrainingFailed, TrainingJob, train_concurrently


def test_a_failing_child_is_one_line_naming_the_kind_and_its_log(tmp_path) -> None:
    missing = tmp_path / "no-dataset"
    jobs = [
        TrainingJob("forward", missing, tmp_path / "f.pt", iterations=10),
        TrainingJob("inverse", missing, tmp_path / "i.pt", iterations=10),
    ]
    with pytest.raises(TrainingFailed) as err:
        train_concurrently(jobs, tmp_path / "logs")
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith("training forward failed (exit 2)")
    assert "train-forward.log" in message
    assert (tmp_path / "logs" / "train-inverse.log").read_text()  # every child's output is kept
    assert not (tmp_path / "f.pt").exists() and not (tmp_path / "i.pt").exists()


def test_job_argv_passes_only_the_options_that_were_set(tmp_path) -> None:
    argv = TrainingJob("inverse", tmp_path, tmp_path / "m.pt", 500, hidden=8).argv()
    assert argv[1:4] == ["-m", "services.inference.train", "inverse"]
    assert argv[argv.index("--hidden") + 1] == "8"
    assert "--layers" not in argv and "--no-linear-skip" not in argv
