"""analysis/ablation.py end to end on a tiny set: the twin repeats, memory and ILC help."""

from __future__ import annotations

import pytest

from analysis.ablation import Setup, markdown, variant
from shared.robot_description import load_arm


@pytest.mark.slow
def test_twin_variant_rows(tmp_path) -> None:
    setup = Setup(trajectories=10, ilc_iterations=2)
    res = variant("twin", setup, tmp_path, load_arm())
    for study, row in res["studies"].items():
        assert row["floor"] > 99.0, study  # the twin repeats itself
        assert 0 < row["linear_no_memory"] < 100 and 0 < row["linear"] < 100, (study, row)
        assert row["ilc"] > max(row["linear"], row["linear_no_memory"]), (study, row)
    assert "| twin |" in markdown({"twin": res})
