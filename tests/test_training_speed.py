"""The training speed-ups (services/inference/train.py) keep results: fused Adam against the
default Adam, the retained-memory allocator setting against the default."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from services.inference.models import ModelConfig, build_model
from services.inference.train import adam

_FAULTS = """
import resource, sys, torch
from services.inference.models import ModelConfig, build_model
from services.inference.train import retain_freed_memory
torch.set_num_threads(1)
if sys.argv[1] == "1":
    assert retain_freed_memory()
m = build_model(ModelConfig.default("forward")).train()
w, y = torch.randn(64, 50, m.config.input_width), torch.randn(64, 7)
def step():
    m.zero_grad(set_to_none=True)
    ((m(w) - y) ** 2).mean().backward()
for _ in range(3):
    step()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5)
"""


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_fused_adam_takes_the_same_steps_as_the_default_adam(kind: str) -> None:
    cfg = ModelConfig.default(kind)
    models = []
    for fused in (True, False):
        torch.manual_seed(0)
        model = build_model(cfg).train()
        init = {k: v.clone() for k, v in model.state_dict().items()}
        opt = adam(model, 1e-3) if fused else torch.optim.Adam(model.parameters(), lr=1e-3)
        w, y = torch.randn(32, cfg.window, cfg.input_width), torch.randn(32, cfg.joints)
        for _ in range(20):
            torch.manual_seed(1)  # the same dropout masks in both runs
            loss = ((model(w) - y) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        models.append(model)
    moved = 0.0
    for (name, p), q in zip(models[0].named_parameters(), models[1].parameters(), strict=True):
        assert torch.allclose(p, q, rtol=1e-4, atol=1e-6), name
        moved = max(moved, float((q.detach() - init[name]).abs().max()))
    assert moved > 1e-3  # the steps did change the parameters


@pytest.mark.slow  # ~40-90 s of training iterations: a performance property
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_retained_memory_stops_page_faults_of_training_iterations() -> None:
    def faults(retain: bool) -> float:
        argv = [sys.executable, "-c", _FAULTS, "1" if retain else "0"]
        return float(subprocess.run(argv, capture_output=True, text=True, check=True).stdout)

    default, retained = faults(False), faults(True)
    # measured 2480 and 130 page faults per iteration at this batch (8100 and 0 at 256). glibc's
    # own mmap threshold is dynamic (it rises after an mmapped block is freed), so the default
    # sometimes faults little too (once 82): what must hold is that retaining keeps the count
    # low, and well below the default whenever the default faults.
    assert retained < 300, (default, retained)
    assert default < 1000 or retained < default / 5, (default, retained)
