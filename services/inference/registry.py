"""The inference service's loaded checkpoints: `<models_dir>/<kind>.pt` for every registered
model kind (what `flextrack train <kind>` writes), validated against the robot's arm.

    registry = ModelRegistry(arm.fingerprint(), arm.dof)
    registry.load(Path("runs/models"))          # at start: missing files are fine
    model = registry.get("inverse")             # raises ModelUnavailable with the reason
    registry.info()                             # name -> {fingerprint, window, params, ...}

`load` builds the new set completely before swapping it in (one reference assignment under
a lock), so a request that already holds a model keeps using it and never sees half a reload.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from services.inference.kind_registry import get_kind, kind_names
from services.inference.models import CheckpointError, CheckpointMeta, load_checkpoint
from shared.errors import FlextrackError

log = logging.getLogger("flextrack.inference.registry")


class ModelUnavailable(FlextrackError, LookupError):
    """No usable model of the requested name; the message says what is loaded and why not."""


@dataclass(frozen=True)
class LoadedModel:
    """One checkpoint in memory."""

    name: str  # its model kind: "forward", "inverse", "linear", ... (kinds.py)
    model: torch.nn.Module  # eval mode, float32
    meta: CheckpointMeta
    path: Path
    fingerprint: str  # sha256 of the checkpoint file (first 16 hex): which weights answered
    fast: Any = None  # the kind's batch-1 evaluator for the stream (FastBiGRUWindow for the
    # BRNN), built (and checked against the model) once at load, shared by every session

    @property
    def window(self) -> int:
        return int(self.meta.config.window)

    def describe(self) -> dict:
        """What ModelInfo.models[name] carries (msgpack-friendly values only)."""
        cfg = self.meta.config
        info = {
            "fingerprint": self.fingerprint,
            "window": cfg.window,
            "params": sum(p.numel() for p in self.model.parameters()),
            "test_mse": float(self.meta.test_mse),
            "train_mse": float(self.meta.train_mse),
            "hidden": cfg.hidden,
            "layers": cfg.layers,
            "path": str(self.path),
            "dataset_fingerprint": self.meta.dataset_fingerprint,
            "arm_fingerprint": self.meta.arm_fingerprint,
            "joint_names": list(self.meta.joint_names),
            "created": self.meta.created,
            "iterations": int(self.meta.iterations),
        }
        kind = get_kind(self.name)
        info["role"], info["streamable"] = kind.role, kind.streamable
        if kind.inverse:  # samples of future q_d the stream waits for per q_f
            info["lookahead"] = cfg.window - 1 - cfg.window // 2
        return info


@dataclass
class LoadReport:
    """Outcome of one `ModelRegistry.scan`."""

    directory: Path
    models: dict[str, LoadedModel] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)  # names without a checkpoint file
    errors: list[str] = field(default_factory=list)  # checkpoints present but refused


def file_fingerprint(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


class ModelRegistry:
    """Thread-safe holder of the current {name: LoadedModel} snapshot."""

    def __init__(self, arm_fingerprint: str, joints: int) -> None:
        self.arm_fingerprint = arm_fingerprint
        self.joints = joints
        self._lock = threading.Lock()
        self._models: dict[str, LoadedModel] = {}
        self.directory: Path | None = None
        self.last_report: LoadReport | None = None

    def scan(self, directory: Path) -> LoadReport:
        """Load every known checkpoint of `directory` without touching the current set."""
        directory = Path(directory)
        report = LoadReport(directory)
        for name in kind_names():
            path = directory / f"{name}.pt"
            if not path.is_file():
                report.missing.append(name)
                continue
            try:
                model, meta = load_checkpoint(path, expect_arm_fingerprint=self.arm_fingerprint)
            except CheckpointError as exc:
                report.errors.append(str(exc))
                continue
            if meta.config.kind != name:
                report.errors.append(f"{path} holds a {meta.config.kind!r} model, not {name!r}")
                continue
            if meta.config.joints != self.joints:
                report.errors.append(
                    f"{path} is a {meta.config.joints}-joint model; this arm has {self.joints}"
                )
                continue
            kind = get_kind(name)  # its dtype: float32 for the GRUs, float64 for the FIR
            model = model.to(kind.dtype).eval()
            for p in model.parameters():
                p.requires_grad_(False)  # autograd still flows to the inputs (ILC)
            with torch.inference_mode():  # torch's lazy init now, not in the first request
                model(torch.zeros(2, meta.config.window, meta.config.input_width))
            fast = kind.fast(model) if kind.fast is not None else None
            report.models[name] = LoadedModel(name, model, meta, path, file_fingerprint(path), fast)
        return report

    def load(self, directory: Path, strict: bool = False) -> LoadReport:
        """Scan `directory` and swap its models in. With `strict`, any refused checkpoint
        (wrong robot, damaged) raises ValueError and the current set is kept."""
        report = self.scan(directory)
        if strict and report.errors:
            raise ValueError(f"not reloading from {report.directory}: " + "; ".join(report.errors))
        if not Path(directory).is_dir():
            log.warning("models directory %s does not exist: no models loaded", directory)
        for err in report.errors:
            log.error("refused checkpoint: %s", err)
        with self._lock:
            self._models = dict(report.models)
            self.directory = Path(directory)
            self.last_report = report
        log.info(
            "models from %s: loaded %s, missing %s",
            directory,
            sorted(report.models) or "none",
            report.missing or "none",
        )
        return report

    def get(self, name: str) -> LoadedModel:
        with self._lock:
            models = self._models
        if name in models:
            return models[name]
        if name not in kind_names():
            raise ModelUnavailable(f"unknown model {name!r}; known models: {list(kind_names())}")
        where = self.directory or "(no models directory)"
        why = ""
        if self.last_report is not None and self.last_report.errors:
            why = " (refused: " + "; ".join(self.last_report.errors) + ")"
        raise ModelUnavailable(
            f"no {name!r} model loaded from {where}{why}; loaded: {sorted(models) or 'none'}. "
            f"Train it (`flextrack train {name}`), then reload (ReloadRequest)"
        )

    def info(self) -> dict[str, dict]:
        with self._lock:
            models = self._models
        return {name: m.describe() for name, m in sorted(models.items())}
