"""Every model kind of the inference service, one `register_kind` entry each.

Adding a kind (a transformer, say) is one new module with its nn.Module (and, for a
closed-form one, its fit) plus one entry here: `flextrack train <name>` trains it, the service
loads `<name>.pt` and serves it (filter, and the stream if it is streamable), and the
coordinator runs it as a feedforward method in `track`, every study and the report (it reads
this table through `python -m services.inference.train --list --json`).

Kinds outside this tree (a test's toy kind, an experiment) are modules named in the
environment variable FLEXTRACK_MODEL_KINDS (comma-separated), each calling `register_kind`
when imported: every process started with that environment (the trainer, the service) has
them.
"""

from __future__ import annotations

import importlib
import os

import torch

from services.inference.fast_bigru import FastBiGRUWindow
from services.inference.kind_registry import ModelKind, register_kind
from services.inference.linear import LinearInverse, fit_linear, refit_linear
from services.inference.models import DEFAULT_MEMORY_S, ForwardGRU, InverseBiGRU, ModelConfig

PLUGINS_ENV = "FLEXTRACK_MODEL_KINDS"


def _forward(joints: int) -> ModelConfig:
    return ModelConfig(
        "forward", joints, 50, hidden=16, layers=4, dropout=0.5, memory_s=DEFAULT_MEMORY_S
    )


def _inverse(joints: int) -> ModelConfig:
    return ModelConfig(
        "inverse", joints, 50, hidden=16, layers=2, dropout=0.0, memory_s=DEFAULT_MEMORY_S
    )


def _linear(joints: int) -> ModelConfig:
    return ModelConfig(
        "linear", joints, 50, hidden=1, layers=1, dropout=0.0, memory_s=DEFAULT_MEMORY_S
    )


# The defaults of the paper's architectures (hidden sizes chosen by measured test error, see
# services/inference/train.py); the order is the order `train --list` and the demo use.
register_kind(
    ModelKind(
        "forward", "forward", _forward, ForwardGRU, method="rnn_ilc",
        title="RNN + ILC + feedback", color="tab:blue",
        summary="causal GRU, command window -> response (ILC, paper Fig. 3a)",
    )
)  # fmt: skip
register_kind(
    ModelKind(
        "inverse", "inverse", _inverse, InverseBiGRU, streamable=True, fast=FastBiGRUWindow.build,
        method="brnn", title="BRNN + feedback", color="tab:green",
        summary="bidirectional GRU, desired window -> command (the BRNN filter, Fig. 3b)",
    )
)  # fmt: skip

register_kind(
    ModelKind(
        "linear", "inverse", _linear, LinearInverse, fit=fit_linear, adapt=refit_linear,
        dtype=torch.float64,
        streamable=True, title="Linear FIR + feedback", color="tab:purple", learned=False,
        summary="least-squares FIR over the BRNN's window: the linear baseline (seconds)",
    )
)  # fmt: skip  # float64: the FIR's taps nearly cancel


def load_plugins(env: dict[str, str] | None = None) -> list[str]:
    """Import the kind modules FLEXTRACK_MODEL_KINDS names; the names imported."""
    names = [n.strip() for n in (env or os.environ).get(PLUGINS_ENV, "").split(",") if n.strip()]
    for name in names:
        importlib.import_module(name)
    return names


load_plugins()
