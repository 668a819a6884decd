"""Training as child processes: one model at a time on the terminal, or several at once.

The coordinator never imports the inference service: it runs `python -m services.inference.train`,
and learns the model kinds there are (the inference service's one registry) from
`model_kinds()`, that command's `--list --json`.
Training uses one torch thread per model (measured as fast as two on this 2-core class of
machine, `services/inference/train.py`), so two models trained side by side take about as long as
one: `train_concurrently` does that, draws one progress bar per model from the children's
`progress IT TOTAL TEST_MSE` lines, and keeps each child's full output in a log file.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from rich.progress import Progress

from services.coordinator.orchestration.compose_file import REPO_ROOT
from services.coordinator.runs.progress import progress_bar, progress_line
from shared.errors import FlextrackError


class TrainingFailed(FlextrackError):
    """A training child process exited with an error."""

    def __init__(self, message: str, returncode: int) -> None:
        super().__init__(message)
        self.returncode = returncode


@dataclass(frozen=True)
class TrainingJob:
    """One `services.inference.train` run; None options take the trainer's defaults."""

    kind: str
    dataset: Path
    out: Path
    iterations: int = 10000
    hidden: int | None = None
    layers: int | None = None
    dropout: float | None = None
    linear_skip: bool = True
    seed: int = 0
    threads: int | None = None

    def argv(self) -> list[str]:
        argv = [sys.executable, "-m", "services.inference.train", self.kind]
        argv += ["--dataset", str(Path(self.dataset).resolve())]
        argv += ["--out", str(Path(self.out).resolve())]
        argv += ["--iterations", str(self.iterations), "--seed", str(self.seed)]
        options = (("--hidden", self.hidden), ("--layers", self.layers))
        for flag, value in (*options, ("--dropout", self.dropout), ("--threads", self.threads)):
            if value is not None:
                argv += [flag, str(value)]
        if not self.linear_skip:
            argv += ["--no-linear-skip"]
        return argv


class ModelKindsUnavailable(FlextrackError, RuntimeError):
    """`python -m services.inference.train --list --json` did not answer with the kinds."""


@functools.cache
def model_kinds() -> tuple[dict, ...]:
    """Every model kind of the inference service: {name, role ("inverse" | "forward"), trainer
    ("gradient" | "fit"), streamable, method, title, color, learned, summary}, in registry
    order. Asked once per process (a child importing torch: ~2-3 s)."""
    argv = [sys.executable, "-m", "services.inference.train", "--list", "--json"]
    proc = subprocess.run(
        argv, cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=120
    )
    try:
        kinds = json.loads(proc.stdout)
    except json.JSONDecodeError:
        kinds = None
    if proc.returncode or not isinstance(kinds, list):
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise ModelKindsUnavailable(f"cannot list the model kinds (exit {proc.returncode}): {last}")
    return tuple(k for k in kinds if isinstance(k, dict) and isinstance(k.get("name"), str))


def child_env() -> dict[str, str]:
    """The environment of a child of the inference service's family (the repo on its path)."""
    path = os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path}


def run_training_job(job: TrainingJob, json_out: bool = False, console=None) -> int:
    """Run one job, its exit code. Its stderr goes to the terminal; its progress lines move a
    bar (runs/progress.py) and its other output is printed (with `json_out`: no bar, the
    child's one JSON object on stdout)."""
    if json_out:
        argv = [*job.argv(), "--json", "--quiet"]
        return subprocess.call(argv, cwd=REPO_ROOT, env=child_env())
    child = subprocess.Popen(
        [*job.argv(), "--progress-lines"], cwd=REPO_ROOT, env=child_env(),
        stdout=subprocess.PIPE, text=True, bufsize=1,
    )  # fmt: skip
    try:
        with progress_bar(console) as bar:
            label = f"train {job.kind}"
            task = bar.add_task(job.kind, total=job.iterations, label=label, detail="")
            for line in child.stdout:
                step = progress_line(line)
                if step is None:
                    bar.console.print(line.rstrip("\n"), markup=False, highlight=False)
                else:
                    bar.update(task, completed=step[0], detail=f"test MSE {step[2]:.3e} rad²")
        return child.wait()
    finally:
        if child.poll() is None:  # Ctrl-C: the child stops too (it writes only at its end)
            child.terminate()
            child.wait(timeout=10)


def train_concurrently(jobs: list[TrainingJob], log_dir: Path, console=None) -> dict[str, float]:
    """Train every job at the same time; seconds per kind. Raises TrainingFailed on any failure.

    Ctrl-C stops every child (their checkpoints are written only at the end, so nothing
    half-written is left behind).
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    progress = progress_bar(console)
    children, readers, tails, seconds = [], [], {}, {}
    t0 = time.perf_counter()
    with progress:
        try:
            for job in jobs:
                task = progress.add_task(job.kind, total=job.iterations,
                                         label=f"train {job.kind:8s}", detail="")  # fmt: skip
                child = subprocess.Popen(
                    [*job.argv(), "--progress-lines"], cwd=REPO_ROOT, env=child_env(),
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                )  # fmt: skip
                tails[job.kind] = deque(maxlen=5)
                log = log_dir / f"train-{job.kind}.log"
                relay_args = (child, log, progress, task, tails[job.kind])
                reader = threading.Thread(target=_relay, args=relay_args, daemon=True)
                reader.start()
                children.append((job, child))
                readers.append(reader)
            for job, child in children:
                child.wait()
                seconds[job.kind] = time.perf_counter() - t0
        finally:
            for _, child in children:
                if child.poll() is None:
                    child.terminate()
                    child.wait(timeout=10)
            for reader in readers:
                reader.join(timeout=5)
    for job, child in children:
        if child.returncode:
            log = log_dir / f"train-{job.kind}.log"
            last = " | ".join(tails[job.kind]) or "no output"
            raise TrainingFailed(
                f"training {job.kind} failed (exit {child.returncode}): {last}; full log: {log}",
                child.returncode,
            )
    return seconds


def _relay(child: subprocess.Popen, log: Path, progress: Progress, task, tail: deque) -> None:
    """Copy a child's output to its log; its progress lines move its bar."""
    with log.open("w") as f:
        for line in child.stdout:
            f.write(line)
            f.flush()
            step = progress_line(line)
            if step is not None:
                progress.update(task, completed=step[0], detail=f"test MSE {step[2]:.3e} rad²")
            elif line.strip():
                tail.append(line.strip())
