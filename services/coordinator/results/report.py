"""Tables (markdown + JSON) and figures for the tracking studies, like the paper's.

    write_report(studies, out_dir, provenance)   # tables.md, tables.json, fig7/8/9 PNGs, runs.npz

Percent improvement is the paper's: per joint (axis), 100 (baseline l2 - method l2) /
baseline l2; the one-number summary is its mean over joints (axes). Where the linear FIR
baseline ran, each learned method also gets `gain_over_linear_pts`: its mean improvement minus
the linear filter's, in percentage points (what learning adds over a linear filter).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from services.coordinator.science.cartesian import tool_positions
from services.coordinator.science.experiments import StudyResult
from services.coordinator.science.methods import is_learned, method_color, method_title
from services.coordinator.science.metrics import (
    learnable_share,
    mean_improvement,
    percent_improvement,
)
from services.coordinator.science.studies import figure_name
from shared.dataset import atomic_write
from shared.robot_description import ArmDescription


def study_table(study: StudyResult) -> dict:
    base = study.runs.get("baseline")
    methods = {}
    for name, run in study.runs.items():
        entry = {
            "title": method_title(name),
            **run.error.to_dict(),
            "mean_l2": run.error.mean_l2,
            "feedforward_seconds": run.seconds,
        }
        if base is not None:
            entry["improvement_pct"] = [
                float(v) for v in percent_improvement(base.error.l2, run.error.l2)
            ]
            entry["mean_improvement_pct"] = mean_improvement(base.error, run.error)
        methods[name] = entry
    linear = methods.get("linear", {}).get("mean_improvement_pct")
    if linear is not None:
        for name, entry in methods.items():
            if is_learned(name):
                entry["gain_over_linear_pts"] = entry["mean_improvement_pct"] - linear
    table = {
        "title": study.title,
        "units": study.units,
        "axes": study.axes,
        "samples": len(study.desired),
        "methods": methods,
        "provenance": study.provenance,
    }
    if study.floor is not None and base is not None:
        table["noise_floor"] = {
            **study.floor.to_dict(),
            "mean_l2": study.floor.mean_l2,
            "pct_of_baseline": 100.0 * study.floor.mean_l2 / base.error.mean_l2,
            "ceiling_improvement_pct": mean_improvement(base.error, study.floor),
        }
        for name, run in study.runs.items():
            methods[name]["learnable_share_pct"] = learnable_share(
                base.error, run.error, study.floor
            )
    return table


def floor_line(table: dict) -> str:
    """'Noise floor ...; share of the learnable error: ...' (empty without a floor)."""
    floor = table.get("noise_floor")
    if floor is None:
        return ""
    shares = [
        f"{e['title']} {e['learnable_share_pct']:.1f} %"
        for name, e in table["methods"].items()
        if name != "baseline" and "learnable_share_pct" in e
    ]
    return (
        f"Run-to-run noise floor (the baseline played twice): mean l2 {floor['mean_l2']:.4f} "
        f"{table['units']}, {floor['pct_of_baseline']:.1f} % of the baseline, so no "
        f"feedforward can improve by more than {floor['ceiling_improvement_pct']:.1f} %. "
        "Share of the learnable error (baseline - floor) each method removed: "
        + ", ".join(shares)
        + "."
    )


def gain_over_linear_line(table: dict) -> str:
    """'BRNN: +5.2 points over linear, ...' (empty when the linear baseline did not run)."""
    parts = [
        f"{e['title']} {e['gain_over_linear_pts']:+.1f}"
        for e in table["methods"].values()
        if "gain_over_linear_pts" in e
    ]
    if not parts:
        return ""
    lin = table["methods"]["linear"]["mean_improvement_pct"]
    return (
        f"Gain over the linear FIR baseline ({lin:+.1f} % itself), in points of mean l2 "
        "improvement: " + ", ".join(parts) + "."
    )


def markdown_table(study: StudyResult) -> str:
    table = study_table(study)
    names = list(table["methods"])
    u = study.units
    head = (
        "| "
        + ("Joint" if u == "rad" else "Axis")
        + " | "
        + " | ".join(f"{table['methods'][m]['title']} l2 ({u}) | l-inf ({u})" for m in names)
        + " |"
    )
    floor = table.get("noise_floor")
    sep = "|---|" + "---|---|" * len(names) + ("---|" if floor else "")
    if floor:
        head += f" noise floor l2 ({u}) |"
    rows = []
    for i, axis in enumerate(study.axes):
        cells = [
            f"{table['methods'][m]['l2'][i]:.4f} | {table['methods'][m]['linf'][i]:.4f}"
            for m in names
        ]
        if floor:
            cells.append(f"{floor['l2'][i]:.4f}")
        rows.append(f"| {axis} | " + " | ".join(cells) + " |")
    if "baseline" in names:
        cells = [f"{table['methods'][m]['mean_improvement_pct']:+.1f} % | " for m in names]
        if floor:
            cells.append(f"{floor['ceiling_improvement_pct']:+.1f} % (ceiling)")
        rows.append("| mean l2 improvement | " + " | ".join(cells) + " |")
        if floor:
            cells = [f"{table['methods'][m]['learnable_share_pct']:.1f} % | " for m in names]
            rows.append("| share of the learnable error | " + " | ".join(cells) + " 100 % |")
    lines = [x for x in (gain_over_linear_line(table), floor_line(table)) if x]
    tail = "".join(f"\n{x}\n" for x in lines)
    return f"### {study.title}\n\n{head}\n{sep}\n" + "\n".join(rows) + "\n" + tail


def plot_joint_study(study: StudyResult, path: Path, methods: list[str] | None = None) -> Path:
    """Desired vs actual per joint, one colour per method (paper Fig. 7 / Fig. 9)."""
    methods = methods or list(study.runs)
    t = np.arange(len(study.desired)) / 100.0
    n = study.desired.shape[1]
    fig, axes = plt.subplots((n + 1) // 2, 2, figsize=(13, 2.3 * ((n + 1) // 2)), sharex=True)
    axes = axes.ravel()
    for j in range(n):
        ax = axes[j]
        ax.plot(t, study.desired[:, j], "k--", lw=1.2, label="desired")
        for m in methods:
            ax.plot(
                t,
                study.runs[m].result.actual[:, j],
                color=method_color(m),
                lw=0.9,
                label=method_title(m),
            )
        ax.set_ylabel(f"{study.axes[j]} (rad)")
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.axis("off")
    for ax in axes[max(n - 2, 0) : n]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle(study.title, y=0.995)
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=min(len(labels), 4),
        fontsize=9,
        bbox_to_anchor=(0.5, 0.965),
    )
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) row ranges where `mask` is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def plot_live(
    desired: np.ndarray,
    actual: dict[str, np.ndarray],
    fallback: np.ndarray,
    axes_names: list[str],
    title: str,
    path: Path,
) -> int:
    """A live teleop run (Fig. 9 style) over the whole drive: desired vs actual per joint for
    every method (NaN rows: a run that did not cover them, not drawn), the tracking error's
    largest joint per method in a last panel, and the main run's fallback ticks shaded.
    Returns the number of samples drawn."""
    t = np.arange(len(desired)) / 100.0
    n = desired.shape[1]
    rows = (n + 2) // 2
    fig, axes = plt.subplots(rows, 2, figsize=(13, 2.3 * rows), sharex=True)
    axes = axes.ravel()
    shaded = _spans(np.asarray(fallback, bool))
    for j in range(n + 1):
        ax = axes[j]
        for a, b in shaded:
            ax.axvspan(t[a], t[min(b, len(t) - 1)], color="tab:red", alpha=0.15, lw=0)
        if j == n:
            for m, q in actual.items():
                err = np.max(np.abs(q - desired), axis=1) * 1e3
                ax.plot(t, err, color=method_color(m), lw=0.9)
            ax.set_ylabel("max |e| (mrad)")
        else:
            ax.plot(t, desired[:, j], "k--", lw=1.2, label="desired")
            for m, q in actual.items():
                ax.plot(t, q[:, j], color=method_color(m), lw=0.9, label=method_title(m))
            ax.set_ylabel(f"{axes_names[j]} (rad)")
        ax.grid(alpha=0.3)
    for ax in axes[n + 1 :]:
        ax.axis("off")
    for ax in axes[max(n - 1, 0) : n + 1]:
        ax.set_xlabel("time (s)")
    handles, labels = axes[0].get_legend_handles_labels()
    if shaded:
        handles.append(plt.Rectangle((0, 0), 1, 1, color="tab:red", alpha=0.15))
        labels.append("fallback ticks (no q_f)")
    fig.suptitle(title, y=0.995)
    fig.legend(handles, labels, loc="upper center", ncol=min(len(labels), 5), fontsize=9,
               bbox_to_anchor=(0.5, 0.965))  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return len(t)


def plot_cartesian_study(study: StudyResult, arm: ArmDescription, path: Path) -> Path:
    """x, y, z of desired and actual tool paths, plus the x-y trace (paper Fig. 8)."""
    desired = tool_positions(arm, study.desired)
    t = np.arange(len(desired)) / 100.0
    fig = plt.figure(figsize=(13, 6))
    grid = fig.add_gridspec(3, 2)
    trace = fig.add_subplot(grid[:, 1])
    trace.plot(desired[:, 0], desired[:, 1], "k--", lw=1.5, label="desired")
    actual = {m: tool_positions(arm, run.result.actual) for m, run in study.runs.items()}
    for i, axis in enumerate("xyz"):
        ax = fig.add_subplot(grid[i, 0])
        ax.plot(t, desired[:, i], "k--", lw=1.2, label="desired")
        for m, xyz in actual.items():
            ax.plot(t, xyz[:, i], color=method_color(m), lw=0.9, label=method_title(m))
            if i == 0:
                trace.plot(
                    xyz[:, 0], xyz[:, 1], color=method_color(m), lw=0.9, label=method_title(m)
                )
        ax.set_ylabel(f"{axis} (m)")
        ax.grid(alpha=0.3)
        if i == 2:
            ax.set_xlabel("time (s)")
    trace.set_xlabel("x (m)")
    trace.set_ylabel("y (m)")
    trace.set_aspect("equal")
    trace.grid(alpha=0.3)
    trace.legend(fontsize=8)
    fig.suptitle(study.title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_runs(studies: list[StudyResult], path: Path) -> Path:
    """Every signal of every run, so figures can be redrawn without re-running."""
    arrays = {}
    for s in studies:
        arrays[f"{s.name}/desired"] = s.desired
        for m, run in s.runs.items():
            for sig in ("feedforward", "command", "actual"):
                arrays[f"{s.name}/{m}/{sig}"] = getattr(run.result, sig)
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
    return path


def provenance_lines(provenance: dict) -> list[str]:
    """Markdown bullets naming what produced the numbers (full detail is in tables.json)."""
    lines = []
    for key, value in provenance.items():
        if key == "models" and isinstance(value, dict):
            for name, m in value.items():
                lines.append(
                    f"- model {name}: `{m.get('path')}` (fingerprint {m.get('fingerprint')}, "
                    f"{m.get('params')} parameters, {m.get('iterations')} iterations, "
                    f"test MSE {m.get('test_mse', float('nan')):.3g} rad^2, "
                    f"dataset {m.get('dataset_fingerprint')})"
                )
        else:
            lines.append(f"- {key}: {value}")
    return lines


def write_report(
    studies: list[StudyResult],
    out_dir: Path,
    arm: ArmDescription,
    provenance: dict,
    extra_figures: dict[str, str] | None = None,
    relative: Callable[[Any], Any] = lambda v: v,
    sections: list[str] | None = None,
) -> dict:
    """Write tables.md, tables.json, figures and raw runs; returns the JSON document.
    `extra_figures` (caption -> file name already in out_dir) are linked too (Fig. 2, 5).
    `relative` rewrites the provenance's paths (Workdir.relative: relative to the work
    directory, so the report names no machine's absolute paths). `sections`: more markdown
    at the end (the adaptation sections, results/adaptation.py)."""
    provenance = relative(provenance)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = {}
    for s in studies:
        path = out_dir / figure_name(s.name, s.units)
        if s.units == "m":
            figures[s.name] = plot_cartesian_study(s, arm, path).name
        else:
            figures[s.name] = plot_joint_study(s, path).name
    doc = {
        "provenance": provenance,
        "studies": {s.name: relative(study_table(s)) for s in studies},
        "figures": figures,
    }
    (out_dir / "tables.json").write_text(json.dumps(doc, indent=2))
    md = ["# flextrack tracking report", "", *provenance_lines(provenance), ""]
    for s in studies:
        md += [markdown_table(s), f"![{s.title}]({figures[s.name]})", ""]
    for caption, name in (extra_figures or {}).items():
        if (out_dir / name).exists():
            md += [f"### {caption}", "", f"![{caption}]({name})", ""]
            doc["figures"][caption] = name
    md += [s for s in sections or () if s]
    (out_dir / "tables.json").write_text(json.dumps(doc, indent=2))
    (out_dir / "tables.md").write_text("\n".join(md))
    save_runs(studies, out_dir / "runs.npz")
    return doc
