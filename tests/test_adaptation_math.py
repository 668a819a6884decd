"""The recovery figures of an adaptation (services/coordinator/science/adaptation.py,
runs/adaptation.py summary)."""

from __future__ import annotations

import math

import pytest

from services.coordinator.runs.adaptation import ADAPTED, adapt_jobs, summary
from services.coordinator.science.adaptation import mean_over_paths, recovery


def test_recovery_is_a_share_of_the_reference_and_of_the_lost_ground() -> None:
    back = recovery(nominal=60.0, adapted=80.0, reference=85.0)
    assert back.recovery_pct == pytest.approx(100 * 80 / 85)
    assert back.gap_closed_pct == pytest.approx(80.0)  # 20 of the 25 points lost
    assert recovery(60.0, 55.0, 85.0).gap_closed_pct < 0  # adapting made it worse: said so
    assert math.isnan(recovery(85.0, 85.0, 85.0).gap_closed_pct)  # nothing was lost


def test_summary_names_the_best_adapted_learned_method() -> None:
    scores = {
        "nominal": {"brnn": {"a": 60.0, "b": 50.0}, "linear": {"a": 58.0, "b": 49.0}},
        ADAPTED: {"brnn": {"a": 80.0, "b": 70.0}, "linear": {"a": 90.0, "b": 90.0}},
        "scratch": {"brnn": {"a": 84.0, "b": 76.0}, "linear": {"a": 80.0, "b": 70.0}},
    }
    out = summary(scores, runs=20, compute_s=61.23, reference="scratch", learned={"brnn"})
    assert out["model"] == "brnn"  # the linear filter is the baseline, not a learned model
    assert out["recovery_pct"] == pytest.approx(100 * 75 / 80)
    assert out["gap_closed_pct"] == pytest.approx(100 * 20 / 25)
    assert out["runs"] == 20 and out["compute_s"] == 61.2
    assert mean_over_paths(scores[ADAPTED]["linear"]) == 90.0
    plain = summary(scores, runs=20, compute_s=1.0, reference=None, learned={"brnn"})
    assert plain["recovery_pct"] is None and plain["mean"]["nominal"]["brnn"] == 55.0


def test_adapt_jobs_need_a_nominal_checkpoint(tmp_path) -> None:
    (tmp_path / "linear.pt").write_bytes(b"x")
    jobs = adapt_jobs(tmp_path, tmp_path / "data", tmp_path / "adapted", ["inverse", "linear"])
    assert [j.kind for j in jobs] == ["linear"]
    assert (
        "--dataset" in jobs[0].argv() and str(tmp_path / "adapted" / "linear.pt") in jobs[0].argv()
    )
    with pytest.raises(FileNotFoundError, match="no checkpoint of inverse"):
        adapt_jobs(tmp_path, tmp_path / "data", tmp_path / "adapted", ["inverse"])
