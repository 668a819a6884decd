"""The registry of model kinds: what a kind is, and the one table every part reads.

A model kind is a name (its checkpoint `<name>.pt`, `ModelConfig.kind`, the `model` of a
FilterRequest or a stream), a role, its default architecture, how to build and train it, the
dtype the service runs it in, whether the stream may serve it, and the feedforward method the
coordinator runs it as. The kinds themselves are registered in `kinds.py` (imported by the
package, so the table is full whenever any inference module is); this module imports no model
code, so models.py, train.py, registry.py and the service can all read the table without an
import cycle.

    kind = get_kind("inverse")            # ConfigError naming the known kinds if unknown
    kind.role, kind.streamable            # "inverse", True
    model = kind.build(config, None)      # an nn.Module with .config
    describe_kinds()                      # what `train --list --json` prints for the coordinator
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from shared.dataset import Dataset
from shared.errors import ConfigError

ROLES = ("inverse", "forward")  # inverse: desired window -> command (filter, stream);
# forward: command window -> response (ILC, gradient)

# models.py (ModelConfig, Normalisation, CheckpointMeta) imports this module: those types are
# Any here, so the dependency runs one way.
Builder = Callable[[Any, Any], nn.Module]  # (ModelConfig, Normalisation | None) -> module
# a closed-form trainer: (dataset, window, test_fraction, seed, memory_s or None) -> model, meta
Fitter = Callable[[Dataset, int, float, int, tuple[float, ...] | None], tuple[nn.Module, Any]]


@dataclass(frozen=True)
class ModelKind:
    """One model kind; `register_kind(ModelKind(...))` makes it trainable, loadable, servable
    and a method of every study."""

    name: str
    role: str  # one of ROLES
    default: Callable[[int], Any]  # joints -> its default architecture (a ModelConfig)
    build: Builder  # (config, normalisation or None) -> module; its .config is `config`
    fit: Fitter | None = None  # closed-form training; None: gradient descent (train.train)
    # closed-form adaptation to new runs, (nominal model, trajectories, prior weight in
    # samples) -> model (adapt.py); None: fine-tuning by gradient descent from the nominal
    adapt: Callable[[nn.Module, list, float], nn.Module] | None = None
    dtype: torch.dtype = torch.float32  # what the service evaluates it in
    streamable: bool = False  # the real-time stream may serve it (inverse role only)
    fast: Callable[[nn.Module], Any] | None = None  # the stream's batch-1 evaluator, or None
    method: str = ""  # the coordinator's feedforward method for it (default: the name)
    title: str = ""  # that method's column title (default: the name)
    color: str = "tab:brown"  # that method's colour in the figures
    learned: bool = True  # a learned model (the report's gain over `linear`)
    summary: str = ""  # one line for `train --list`

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ConfigError(f"model kind {self.name!r}: role must be one of {ROLES}")
        if self.streamable and self.role != "inverse":
            raise ConfigError(f"model kind {self.name!r}: only inverse kinds can be streamed")

    @property
    def inverse(self) -> bool:
        return self.role == "inverse"

    def describe(self) -> dict:
        """The kind as plain values: what the coordinator reads (`train --list --json`)."""
        return {
            "name": self.name,
            "role": self.role,
            "trainer": "gradient" if self.fit is None else "fit",
            "streamable": self.streamable,
            "dtype": str(self.dtype).removeprefix("torch."),
            "method": self.method or self.name,
            "title": self.title or self.name,
            "color": self.color,
            "learned": self.learned,
            "summary": self.summary,
        }


KINDS: dict[str, ModelKind] = {}


def register_kind(kind: ModelKind) -> ModelKind:
    """Add a kind (a second one of the same name is refused: one home per kind)."""
    if kind.name in KINDS and KINDS[kind.name] is not kind:
        raise ConfigError(f"model kind {kind.name!r} registered twice")
    KINDS[kind.name] = kind
    return kind


def get_kind(name: str) -> ModelKind:
    if name not in KINDS:
        raise ConfigError(f"model kind must be one of {tuple(KINDS)}, got {name!r}")
    return KINDS[name]


def kind_names() -> tuple[str, ...]:
    return tuple(KINDS)


def role_of(model: Any) -> str | None:
    """The role of a model (anything with a `.config.kind`), None if it has no known kind."""
    kind = getattr(getattr(model, "config", None), "kind", None)
    return KINDS[kind].role if kind in KINDS else None


def describe_kinds() -> list[dict]:
    return [k.describe() for k in KINDS.values()]
