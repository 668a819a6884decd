"""After every tracked run: do the models still fit the robot?

    verdicts = check_runs(env.inference, "baxter", {"brnn": (q_c, q)}, paths.fit_status,
                          "track my.csv", console.print)

Each run (the command q_c sent and the q measured) goes to the inference service's fit
check (services/inference/fit_check.py), which compares every loaded model's prediction error
on it with what the model achieved on its own test set and with what nominal runs of that
speed reach, on the joint where it is worst. Per model, the verdict of a set of runs (a
study's methods) is the median figure over them, and the joint named is the worst joint of
the run at that median. A model that no longer fits gets one line (with the figure, the
joint and what to do); when all fit, one line says so. The latest verdict per
robot per model is kept in WORKDIR/fit_status.json (atomic write) for `flextrack status`.

A check that fails (no inference service, a timeout, a refused run) says so in one line and
returns None: it never fails the run it judges.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from shared.dataset import atomic_write

STATUS_VERSION = 1
Log = Callable[[str], None]


class FitService(Protocol):
    """What the check needs of the inference client (clients.inference.InferenceClient)."""

    def info(self) -> Any: ...
    def fit(self, command: np.ndarray, measured: np.ndarray, models: tuple[str, ...]) -> Any: ...


@dataclass(frozen=True)
class Verdict:
    """One model's fit to one robot, from the runs of one tracked command."""

    model: str
    ratio: float  # median over the runs of the fit figure (services/inference/fit_check.py:
    # the worst joint's prediction error over what nominal runs of that speed reach)
    threshold: float  # above it the model no longer fits
    runs: int  # runs checked
    over: int  # of them over the threshold
    fingerprint: str  # which checkpoint was judged
    source: str  # what ran: "study sinusoid", "track my.csv", "teleop"
    when: str  # UTC, ISO 8601
    joint: str = ""  # the worst joint of the median run ("" from a service before it)

    @property
    def fits(self) -> bool:
        return self.ratio <= self.threshold


def combine(replies: list[Any], source: str) -> dict[str, Verdict]:
    """Per model, the verdict of the runs' FitReplies."""
    per_model: dict[str, list[dict]] = {}
    for reply in replies:
        for name, fit in reply.fits.items():
            per_model.setdefault(name, []).append(fit)
    when = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    out = {}
    for name, fits in sorted(per_model.items()):
        threshold = float(fits[-1]["threshold"])
        ratios = [float(f["ratio"]) for f in fits]
        median = statistics.median(ratios)
        at = min(fits, key=lambda f: abs(float(f["ratio"]) - median))  # the run at the median
        out[name] = Verdict(
            name, median, threshold, len(ratios), sum(r > threshold for r in ratios),
            str(fits[-1].get("fingerprint", "")), source, when, _joint(at),
        )  # fmt: skip
    return out


def _joint(fit: Mapping) -> str:
    """The worst joint's name of one FitReply entry, bounded; "" when it has none."""
    joint = fit.get("joint", "")
    return joint[:32] if isinstance(joint, str) and joint.isprintable() else ""


def mismatch_line(robot: str, v: Verdict) -> str:
    """The one line of a model that no longer fits."""
    where = f" on joint {v.joint}" if v.joint else " on its worst joint"
    return (
        f"model {v.model} no longer fits robot {robot}: its prediction error{where} is "
        f"{v.ratio:.1f}x the most nominal runs of that speed reach (threshold {v.threshold:g}; "
        f"{v.source}, {v.over} of {v.runs} runs over) — run `flextrack adapt`"
    )


def summary_lines(robot: str, verdicts: Mapping[str, Verdict]) -> list[str]:
    """A line per model that no longer fits, or one line that they all fit."""
    bad = [mismatch_line(robot, v) for v in verdicts.values() if not v.fits]
    if bad or not verdicts:
        return bad
    ratios = ", ".join(
        f"{v.model} {v.ratio:.2f}x" + (f" ({v.joint})" if v.joint else "")
        for v in verdicts.values()
    )
    limits = ", ".join(f"{v.threshold:g}" for v in verdicts.values())
    return [f"fit check: the models fit robot {robot} ({ratios} of what nominal runs reach on "
            f"the worst joint; thresholds {limits})"]  # fmt: skip


def check_runs(
    inference: FitService | None,
    robot: str,
    runs: Mapping[str, tuple[np.ndarray, np.ndarray]],
    status_path: Path,
    source: str,
    log: Log,
) -> dict[str, Verdict] | None:
    """Fit-check each run (name -> (q_c, q)), print the verdict, record it; None (and one
    line) when the check could not be made. Never raises."""
    if inference is None or not runs:
        return None
    replies, errors = [], []
    try:
        models = sorted(inference.info().models)
    except Exception as exc:  # any failure of the check: the run itself stands
        models, errors = [], [f"info: {type(exc).__name__}: {exc}"]
    # one model per request: three paper-scale models on a 25 s run take 3.2 s on the loaded
    # 2-core host, one well inside the service's 5 s request budget
    for name, (command, measured) in runs.items():
        for model in models:
            try:
                replies.append(inference.fit(command, measured, models=(model,)))
            except Exception as exc:
                errors.append(f"{name}: {type(exc).__name__}: {exc}")
    try:
        verdicts = combine(replies, source)
    except (KeyError, TypeError, ValueError) as exc:  # a malformed reply: no verdict
        verdicts, errors = {}, [*errors, f"reply: {type(exc).__name__}: {exc}"]
    if not verdicts:
        why = errors[0] if errors else "no model loaded"
        log(f"fit check unavailable ({why}); the run is unaffected")
        return None
    for line in summary_lines(robot, verdicts):
        log(line)
    try:
        record(status_path, robot, verdicts)
    except (OSError, ValueError) as exc:
        log(f"fit check: could not save {status_path}: {exc}")
    return verdicts


def check_study(
    inference: FitService | None, robot: str, study: Any, status_path: Path, source: str, log: Log
) -> dict[str, Verdict] | None:
    """`check_runs` over every method run of a StudyResult (science.experiments)."""
    runs = {m: (r.result.command, r.result.actual) for m, r in study.runs.items()}
    return check_runs(inference, robot, runs, status_path, source, log)


def load_status(path: Path) -> dict[str, dict[str, dict]]:
    """robot -> model -> the latest verdict (as saved); {} when none or unreadable."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    robots = data.get("robots") if isinstance(data, dict) else None
    return robots if isinstance(robots, dict) else {}


def record(path: Path, robot: str, verdicts: Mapping[str, Verdict]) -> None:
    """Merge the verdicts into the status file (atomic: a reader sees the old or new file)."""
    path = Path(path)
    robots = load_status(path)
    mine = robots.setdefault(robot, {})
    for name, v in verdicts.items():
        mine[name] = asdict(v) | {"fits": v.fits}
    text = json.dumps({"version": STATUS_VERSION, "robots": robots}, indent=1).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(text))


def status_rows(path: Path) -> list[tuple[str, ...]]:
    """(robot, model, verdict, ratio, threshold, source, when, joint) per saved verdict."""
    rows = []
    for robot, models in sorted(load_status(path).items()):
        for name, v in sorted(models.items()):
            try:
                ratio, threshold = float(v["ratio"]), float(v["threshold"])
            except (KeyError, TypeError, ValueError):
                continue
            verdict = "fits" if ratio <= threshold else "no longer fits"
            rows.append((robot, name, verdict, f"{ratio:.2f}x", f"{threshold:g}",
                         str(v.get("source", "")), str(v.get("when", "")),
                         _joint(v)))  # fmt: skip
    return rows
