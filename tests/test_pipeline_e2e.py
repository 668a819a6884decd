"""The whole pipeline at toy scale, through the CLI and live services on loopback:
collect -> train both models -> all four studies -> report. The services are started by
`flextrack demo` itself (embedded set on a free port) and stopped when it returns."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.teleop_script import random_user_script, save_script
from shared.transport import free_port

REPO = Path(__file__).resolve().parents[1]
# The toy demo is the suite's one long run (collection, 3 trainings, 4 studies): its fixture
# needs more than the suite's 300 s per test on a loaded 2-core host.
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("demo")
    script = save_script(random_user_script(seed=3, duration_s=3.0), work / "short_user.json")
    argv = [
        sys.executable,
        "-m",
        "services.coordinator",
        "--workdir",
        str(work),
        "--connect",
        f"tcp/127.0.0.1:{free_port()}",
        "demo",
        "--random",
        "3",
        "--sinusoid",
        "9",
        "--segments",
        "2",
        "--length",
        "800",
        "--iterations",
        "200",
        "--emulators",
        "2",
        "--study-samples",
        "600",
        "--teleop-script",
        str(script),
        "--robot-ilc",
        "1",
        "--limit",
        "1",
    ]
    env = {**os.environ, "COLUMNS": "200"}
    proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"demo failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return work, proc


@pytest.mark.integration
def test_collection_uses_every_emulator(demo_run) -> None:
    """The coupling test's command lease must not lock collect out of the first emulator."""
    _, proc = demo_run
    out = " ".join(proc.stderr.split())  # progress and logs go to stderr
    assert "does not hold the command lease" not in out
    per_robot = re.search(r"per robot \{'baxter': (\d+), 'baxter-2': (\d+)\}", out)
    assert per_robot, out[-2000:]
    assert min(int(n) for n in per_robot.groups()) > 0


@pytest.mark.integration
def test_report_structure(demo_run) -> None:
    work, _ = demo_run
    doc = json.loads((work / "report" / "tables.json").read_text())
    assert set(doc["studies"]) == {"sinusoid", "random", "cartesian", "teleop"}
    for name, study in doc["studies"].items():
        n_axes = 3 if name == "cartesian" else 7
        assert len(study["axes"]) == n_axes
        for method, entry in study["methods"].items():
            assert len(entry["l2"]) == n_axes and len(entry["linf"]) == n_axes, (name, method)
            assert all(np.isfinite(entry["l2"])) and all(np.isfinite(entry["linf"]))
    assert set(doc["studies"]["teleop"]["methods"]) == {"baseline", "linear", "brnn_realtime"}
    expected = {
        "baseline", "linear", "rnn_ilc", "brnn", "rnn_ilc+robot_ilc", "brnn+robot_ilc", "limit",
    }  # fmt: skip
    assert set(doc["studies"]["sinusoid"]["methods"]) == expected
    for fig in (
        "fig2_coupling.png",
        "fig5_manipulability.png",
        "fig7_sinusoid.png",
        "fig7_random.png",
        "fig8_cartesian.png",
        "fig9_teleop.png",
    ):
        assert (work / "report" / fig).stat().st_size > 5000, fig
    assert "dataset_fingerprint" in doc["provenance"]
    assert doc["provenance"]["plant"] == "baxter"  # the default plant
    for study in doc["studies"].values():  # what learning adds over a linear filter
        learned = [e for m, e in study["methods"].items() if m.startswith(("rnn", "brnn"))]
        assert learned and all("gain_over_linear_pts" in e for e in learned)
    assert "| left_s0 |" in (work / "report" / "tables.md").read_text()


@pytest.mark.integration
def test_learned_methods_beat_baseline_on_the_sinusoid(demo_run) -> None:
    work, _ = demo_run
    methods = json.loads((work / "report" / "tables.json").read_text())["studies"]["sinusoid"][
        "methods"
    ]
    base = methods["baseline"]["mean_l2"]
    for m in ("rnn_ilc", "brnn"):
        assert methods[m]["mean_l2"] < base, (m, methods[m]["mean_l2"], base)
    assert methods["limit"]["mean_l2"] < base


@pytest.mark.integration
@pytest.mark.slow  # 15-20 s of service start-ups; collection's resume is in test_dataset.py
def test_rerun_reuses_everything(demo_run) -> None:
    """A second demo with the same settings collects nothing, trains nothing, reruns no study."""
    _, first = demo_run
    argv = list(first.args)
    argv[argv.index("--connect") + 1] = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        argv,
        cwd=REPO,
        env={**os.environ, "COLUMNS": "200"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    assert "14/14 already collected" in out
    assert out.count("reused (--fresh to retrain)") == 3  # forward, inverse, linear
    assert out.count("reusing the saved run") == 4


@pytest.mark.integration
@pytest.mark.slow  # 17 s of embedded start-ups; track on a file runs in test_model_kinds.py, the
# file checks in test_trajectories.py
def test_track_any_trajectory_file_with_the_trained_models(demo_run, tmp_path) -> None:
    """`flextrack track` on a user CSV prints the table as one JSON object; a bad file is
    refused with a message naming the problem."""
    from services.coordinator.science import trajectories as tj
    from shared.robot_description import load_arm

    work, _ = demo_run
    arm = load_arm()
    csv = tj.save_csv(
        tmp_path / "mine.csv", tj.test_random(arm, tj.GeneratorParams(n_samples=600)), arm
    )
    base = [
        sys.executable,
        "-m",
        "services.coordinator",
        "--workdir",
        str(work),
        "--connect",
        f"tcp/127.0.0.1:{free_port()}",
        "track",
    ]
    proc = subprocess.run(
        [*base, "--trajectory", str(csv), "--methods", "baseline,linear,brnn", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads(proc.stdout)
    assert set(table["methods"]) == {"baseline", "linear", "brnn"} and table["samples"] == 600
    assert np.isfinite(table["methods"]["linear"]["mean_improvement_pct"])
    assert "gain_over_linear_pts" in table["methods"]["brnn"]
    assert str(work / "models" / "inverse.pt") in proc.stderr  # says which models it used
    bad = tmp_path / "bad.csv"
    bad.write_text("left_s0,left_s1\n0,0\n")
    proc = subprocess.run(
        [*base, "--trajectory", str(bad)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0
    assert "left_e0" in proc.stderr  # names a missing joint column
