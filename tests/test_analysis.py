"""analysis/ablation.py end to end on a tiny set: the twin repeats, memory and ILC help."""

from __future__ import annotations

import numpy as np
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


@pytest.mark.slow  # ~10 s of plant runs: analysis code, not the product's
def test_levers_ilc_targets_and_rest_diagnostic(tmp_path) -> None:
    """analysis/levers.py on a tiny set: the ILC targets' trials converge on the plant, the
    stored pairs are (desired path, input found for it), and the rest diagnostic reports
    the plant's sag and each filter's offset at every pose."""
    from analysis.ablation import Bench
    from analysis.levers import PLANT_SEED, Setup, _spec, collect, ilc_targets, static_offsets
    from services.inference.linear import fit_linear
    from services.robot_emulator.config import plant_config

    bench = Bench(plant_config("baxter", seed=PLANT_SEED), load_arm())
    source = collect(bench, tmp_path / "ol", _spec(Setup(trajectories=10)))
    targets = ilc_targets(bench, source, tmp_path / "ilc", iterations=2)
    first, target = source.load_arrays()[0], targets.load_arrays()[0]
    assert np.array_equal(target.q, first.q_d)  # the path the input was found for
    assert not np.allclose(target.q_d, first.q_d)  # the input differs from the path
    lagged = np.sqrt(np.sum((first.q - first.q_d) ** 2))
    assert np.sqrt(np.sum((bench.open_loop(target.q_d) - first.q_d) ** 2)) < 0.7 * lagged
    rows = static_offsets(bench, {"linear": fit_linear(source)[0]}, seconds=3.0)
    assert {"home", "cartesian start"} <= set(rows)
    for row in rows.values():
        assert 0 <= row["plant_sag_rad"] < 0.05 and 0 <= row["linear_offset_rad"] < 0.1, row
