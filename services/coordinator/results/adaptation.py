"""The report's adaptation sections (issue 29): the adaptation study of changed arms
(`analysis/adaptation.py`'s summary.json) and the user's own adapted sets
(`<models>/adapted/<name>/adapt.json`, written by `flextrack adapt`)."""

from __future__ import annotations

import json
import math
from pathlib import Path


def _cell(values: dict) -> str:
    return " / ".join(f"{v:.1f}" for v in values.values()) if values else "-"


def study_markdown(doc: dict) -> str:
    """Per variant and model: the mean l2 reduction (%) per unseen path of the nominal models,
    the adapted ones after each number of runs, models from scratch and robot ILC."""
    runs = doc["setup"]["runs"]
    cols = ["nominal", *(f"adapted_{n}" for n in runs), "scratch"]
    heads = ["nominal", *(f"adapted, {n} runs" for n in runs), "from scratch"]
    paths = None
    lines = []
    for name, res in doc["variants"].items():
        red = res["reduction"]
        paths = paths or list(red["ilc"])
        for model in ("inverse", "linear"):
            cells = [_cell(red.get(f"{c}_{model}", {})) for c in cols]
            lines.append(f"| {name} | {model} | " + " | ".join(cells) + f" | {_cell(red['ilc'])} |")
    head = "| arm | model | " + " | ".join(heads) + " | robot ILC |"
    table = [head, "|---" * (len(heads) + 3) + "|", *lines]
    summary = ["| arm | adapted model | recovery_pct | gap_closed_pct | runs | compute_s |",
               "|---|---|---|---|---|---|"]  # fmt: skip
    for name, res in doc["variants"].items():
        summary.append(
            f"| {name} | {res['model']} | {res['recovery_pct']:.1f} | "
            f"{res['gap_closed_pct']:.1f} | {res['runs']} | {res['compute_s']:.0f} |"
        )
    return "\n".join([
        "## Adapting to a changed arm", "",
        f"Mean per-joint l2 reduction (%) on the unseen paths {' / '.join(paths or [])}, "
        f"k = {doc['setup'].get('gain', 0.4)}:", "", *table, "", *summary, "",
    ])  # fmt: skip


def adapted_sets(models_dir: Path) -> list[dict]:
    """Every `flextrack adapt` result under `models_dir/adapted/` (unreadable ones skipped)."""
    out = []
    for path in sorted(models_dir.glob("adapted/*/adapt.json")):
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        out.append({"name": path.parent.name, **doc})
    return out


def adapted_sets_markdown(sets: list[dict]) -> str:
    """One row per adapted set and method: nominal -> adapted mean reduction."""
    if not sets:
        return ""
    lines = ["## Adapted model sets (`flextrack adapt`)", "",
             "| set | runs | CPU s | method | nominal | adapted | recovery |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in sets:
        means = s.get("mean", {})
        for method, adapted in means.get("adapted", {}).items():
            nominal = means.get("nominal", {}).get(method, math.nan)
            back = s.get("recovery_pct") if method == s.get("model") else None
            lines.append(
                f"| {s['name']} | {s['runs']} | {s['compute_s']:.0f} | {method} | "
                f"{nominal:.1f} | {adapted:.1f} | {'-' if back is None else f'{back:.0f} %'} |"
            )
    return "\n".join([*lines, ""])
