"""What every coordinator command needs: which robot, which Zenoh network, where files go.

Read once, at the CLI edge (`cli/app.py`'s callback), then passed down explicitly. Every
path under --workdir comes from `Workdir` (ctx.paths), so each has one spelling.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared.keys import DEFAULT_ROBOT
from shared.transport import ZenohSettings


@dataclass(frozen=True)
class Workdir:
    """Every file the coordinator writes or reads under --workdir."""

    root: Path

    @property
    def train_dataset(self) -> Path:
        return self.root / "data" / "train"

    @property
    def models(self) -> Path:
        return self.root / "models"

    def checkpoint(self, kind: str) -> Path:
        return self.models / f"{kind}.pt"

    @property
    def demo_state(self) -> Path:  # which checkpoints `demo` trained on which dataset
        return self.models / "demo_state.json"

    @property
    def studies(self) -> Path:
        return self.root / "studies"

    @property
    def report(self) -> Path:  # tables, the study figures and Fig. 2 / Fig. 5
        return self.root / "report"

    def figure(self, name: str) -> Path:
        return self.report / name

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def teleop(self) -> Path:  # live teleop recordings
        return self.root / "teleop"

    @property
    def fit_status(self) -> Path:  # the latest fit verdict per robot per model (fit check)
        return self.root / "fit_status.json"

    @property
    def services_state(self) -> Path:  # what `flextrack up` started, for status/down
        return self.root / "services.json"

    def relative(self, value: Any) -> Any:
        """`value` with every path string under the work directory made relative to it
        (recursing into dicts and lists), so a report names no machine's absolute paths."""
        if isinstance(value, dict):
            return {k: self.relative(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return type(value)(self.relative(v) for v in value)
        if isinstance(value, Path) or (isinstance(value, str) and "/" in value):
            try:
                return Path(value).resolve().relative_to(self.root.resolve()).as_posix()
            except ValueError:  # outside the work directory: kept as given
                return str(value)
        return value


@dataclass
class CliContext:
    settings: ZenohSettings = field(default_factory=ZenohSettings)
    robot: str = DEFAULT_ROBOT  # robot id: key prefix flextrack/<robot>/...
    workdir: Path = Path("runs")  # datasets, models, reports, logs of the embedded services
    embedded: bool = True  # start services when none are running
    plant: str | None = None  # --plant: emulator plant profile for started emulators
    variant: str | None = None  # --variant: a changed arm (payload-2kg, unit-<seed>, worn)
    record: Path | None = None  # --record FILE.mcap: every flextrack/** stream of the run
    rt_priority: int = 0  # --rt-priority: SCHED_FIFO for the 100 Hz paths of embedded
    # services and of the teleop relay (0: off; shared hosts and CI run without it)

    @property
    def paths(self) -> Workdir:
        return Workdir(self.workdir)
