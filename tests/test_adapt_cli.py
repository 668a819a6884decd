"""`flextrack adapt` end to end on loopback: a changed emulator (`--variant payload-2kg`),
new runs collected, every model adapted in a child process into models/adapted/<name>/,
nominal and adapted scored on an unseen path, one JSON object; the nominal files untouched.
The models are the kinds' untrained defaults (`train --untrained`): this is about the
mechanics, tests/test_adapt.py about what adapting achieves."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.inference.train import main as train_main
from shared.transport import free_port

REPO = Path(__file__).resolve().parents[1]


def _untrained(models: Path, kind: str) -> None:
    """`python -m services.inference.train KIND --untrained` (in process: no torch start-up)."""
    assert train_main([kind, "--untrained", "--out", str(models / f"{kind}.pt")]) == 0


@pytest.mark.integration
@pytest.mark.slow  # ~30 s of services, adapting children and scoring; the adapting itself is
# in test_adapt.py (default suite)
def test_adapt_on_a_heavier_arm_keeps_the_nominal_models(tmp_path) -> None:
    models = tmp_path / "models"
    for kind in ("inverse", "linear", "forward"):
        _untrained(models, kind)
    before = {p.name: p.read_bytes() for p in models.glob("*.pt")}
    argv = [
        sys.executable, "-m", "services.coordinator", "--workdir", str(tmp_path),
        "--connect", f"tcp/127.0.0.1:{free_port()}", "--variant", "payload-2kg", "adapt",
        "--runs", "2", "--length", "600", "--iterations", "5", "--check", "sinusoid",
        "--samples", "600", "--name", "heavy", "--json",
    ]  # fmt: skip
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)["variants"]["heavy"]
    assert result["runs"] == 2 and result["compute_s"] > 0
    assert result["recovery_pct"] is None  # no from-scratch reference given
    for name in ("nominal", "adapted"):
        assert np.isfinite(result["mean"][name]["brnn"]), result
    assert {p.name: p.read_bytes() for p in models.glob("*.pt")} == before
    adapted = models / "adapted" / "heavy"
    assert {p.name for p in adapted.glob("*.pt")} == set(before)
    saved = json.loads((adapted / "adapt.json").read_text())
    assert saved["nominal"] == str(models.resolve()) and len(saved["models"]) == 3
    assert {m["method"] for m in saved["models"]} == {"fine-tune", "recursive least squares"}
    assert (tmp_path / "data" / "adapt-heavy" / "meta.json").is_file()  # the new runs are kept
