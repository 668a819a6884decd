"""The one progress layout of the coordinator's long steps (collection, training).

    with progress_bar(console=console) as bar:
        task = bar.add_task("", total=n, label="collect", detail="")
        bar.update(task, completed=k, detail="test MSE 1.2e-4 rad²")

Every bar reads: what (label), the bar, done/total, a detail (an MSE, ...), elapsed, remaining.
The trainer (a child process, `python -m services.inference.train --progress-lines`) draws
no bar of its own: it prints `progress IT TOTAL TEST_MSE` lines, and the coordinator draws them
here (`runs/training.py`).
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bar(console: Console | None = None) -> Progress:
    """A rich Progress whose tasks carry the fields `label` and `detail`."""
    return Progress(
        TextColumn("{task.fields[label]}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[detail]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console,
    )  # fmt: skip


def progress_line(line: str) -> tuple[int, int, float] | None:
    """(iteration, total, test MSE rad²) of a trainer's `progress IT TOTAL TEST_MSE` line."""
    parts = line.split()
    if len(parts) != 4 or parts[0] != "progress":
        return None
    try:
        return int(parts[1]), int(parts[2]), float(parts[3])
    except ValueError:
        return None
