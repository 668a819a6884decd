"""A live teleop recording, saved: WORKDIR/teleop/live-<time>.{npz,md,json,png}.

The raw run (.npz), the table (.md, .json) and the figure (.png): the whole drive always, and
the comparison over the ticks every run covers, saying so (`coverage_line`). The first run of
`runs` is the drive (the compensated run, or the baseline without compensation); the others
are its replays.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.coordinator.results.report import markdown_table, plot_live, study_table
from services.coordinator.science.experiments import StudyResult
from services.coordinator.science.methods import method_title
from services.coordinator.science.realtime import RealtimeRun
from services.coordinator.science.teleop import teleop_study


@dataclass
class SavedLive:
    """What was saved, for the caller to show: the tables and the lines saying where."""

    whole: StudyResult  # the whole drive
    compared: StudyResult  # every run over the ticks they all cover (`whole` if one run)
    coverage: str  # what the comparison covers, in words
    line: str  # ticks, why it ended, fallback ticks, where data, figure and table are


def coverage_line(runs: dict[str, RealtimeRun], main: str, compared: int) -> str:
    """What the comparison covers, in words: every run's ticks and why it ended."""
    whole = len(runs[main].record.actual)
    parts = [
        f"{name} {len(r.record.actual)} ticks ({r.ended or 'done'})" for name, r in runs.items()
    ]
    if compared >= whole:
        return f"Compared over the whole drive, {whole} ticks: " + ", ".join(parts) + "."
    return (
        f"Compared over the {compared} of {whole} ticks every run covers (the rest of the "
        f"drive has no comparison; its own table is above): " + ", ".join(parts) + "."
    )


def save_live(out: Path, runs: dict[str, RealtimeRun], provenance: dict) -> SavedLive | None:
    """Save the drive and its replays next to `out` (.npz, .md, .json, .png); None when
    nothing was recorded (fewer than two ticks)."""
    main_name = next(iter(runs))
    main = runs[main_name]
    data = main.record.arrays()
    if len(data["actual"]) < 2:
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    raw = {f"{name}_{k}": v for name, r in runs.items() for k, v in r.record.arrays().items()}
    np.savez_compressed(
        out.with_suffix(".npz"), **data, **raw, events=np.array(main.record.events, dtype=str)
    )
    gain = provenance["gain"]
    whole = teleop_study({main_name: main}, gain, provenance, f"Live teleoperation, the whole "
                         f"drive ({method_title(main_name)})")  # fmt: skip
    compared = whole
    if len(runs) > 1:
        title = "Live teleoperation, real-time BRNN vs baseline (Table IV)"
        compared = teleop_study(runs, gain, provenance, title)
    line = coverage_line(runs, main_name, len(compared.desired))
    figure_samples = _live_figure(out.with_suffix(".png"), whole, runs, main_name)
    text = markdown_table(whole)
    if compared is not whole:
        text += "\n" + markdown_table(compared)
    out.with_suffix(".md").write_text(text + f"\n{line}\n")
    notes = _notes(compared)
    table = {
        **study_table(compared), "notes": notes, "coverage": line,
        "whole_drive": {**study_table(whole), "notes": _notes(whole)},
        "figure": {"samples": figure_samples},
    }  # fmt: skip
    out.with_suffix(".json").write_text(json.dumps(table, indent=2, default=str))
    return SavedLive(whole, compared, line, _saved_line(out, data, provenance, notes))


def _notes(study: StudyResult) -> dict:
    """Each run's notes (fallback ticks, latency, lost samples, reference delay), no events."""
    return {n: {k: v for k, v in r.notes.items() if k != "events"} for n, r in study.runs.items()}


def _live_figure(
    path: Path, whole: StudyResult, runs: dict[str, RealtimeRun], main_name: str
) -> int:
    """Fig. 9 of the whole drive: every run at the main run's q_d samples (NaN where it has
    none), the error panel, the main run's fallback ticks shaded."""
    main = runs[main_name].record.arrays()
    n = len(whole.desired)
    rows = {int(i): r for r, i in enumerate(main["index"][:n])}
    actual = {}
    for name, run in runs.items():
        a = run.record.arrays()
        q = np.full((n, whole.desired.shape[1]), np.nan)
        if name == main_name or len(a["index"]) != len(a["actual"]):
            q[: min(n, len(a["actual"]))] = a["actual"][:n]
        else:
            for i, row in zip(a["index"], a["actual"], strict=True):
                if int(i) in rows:
                    q[rows[int(i)]] = row
        actual[name] = q
    return plot_live(whole.desired, actual, main["fallback"][:n], whole.axes, whole.title, path)


def _saved_line(out: Path, data: dict, provenance: dict, notes: dict) -> str:
    fallback = {n: r.get("fallback_ticks", 0) for n, r in notes.items()}
    latency = next((r["stream_latency_p99_ms"] for r in notes.values()
                    if "stream_latency_p99_ms" in r), None)  # fmt: skip
    return (
        f"{len(data['actual'])} ticks ({provenance.get('ended')}), fallback ticks "
        f"{fallback}"
        + ("" if latency is None else f", BRNN stream latency p99 {latency:.0f} ms")
        + f"; data: {out.with_suffix('.npz')}; figure: {out.with_suffix('.png')}; "
        f"table: {out.with_suffix('.md')}"
    )
