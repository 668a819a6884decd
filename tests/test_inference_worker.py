"""The inference service's compute worker: whole-trajectory work in a child process (so the
stream never shares a GIL with it), the same answers as in process, refusals, restarts."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from fakes.inference import random_model, smooth_trajectory, write_checkpoint

from services.inference.feedforward import brnn_filter
from services.inference.worker import ComputeWorker, WorkerError
from shared.robot_description import load_arm

FP = load_arm().fingerprint()
T = 10


def traj(n: int, seed: int) -> np.ndarray:
    return smooth_trajectory(np.random.default_rng(seed), n)


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    models = tmp_path_factory.mktemp("worker_models")
    inverse = random_model("inverse", window=T, seed=2)
    write_checkpoint(models / "inverse.pt", inverse, FP)
    write_checkpoint(models / "forward.pt", random_model("forward", window=T, seed=1), FP)
    w = ComputeWorker(models, FP, 7)
    yield w, inverse
    w.close()


def test_child_process_answers_like_the_service_process_and_relays_progress(worker) -> None:
    w, inverse = worker
    assert w.pid is not None and w.pid != os.getpid()
    q_d = traj(60, seed=1)
    np.testing.assert_allclose(
        w.call("filter", {"model": "inverse", "desired": q_d}), brnn_filter(inverse, q_d)
    )
    seen: list[int] = []
    config = {"max_iterations": 3, "tolerance": 0.0, "adjoint": "exact", "floor": 0.0}
    args = {"model": "forward", "desired": q_d, "initial": None, "config": config}
    res = w.call("ilc", args, progress=lambda k, _err: seen.append(k))
    assert res.u.shape == q_d.shape and seen[0] == 0 and len(seen) == len(res.error_history)


def test_refusals_keep_the_worker_and_a_dead_child_is_replaced(worker) -> None:
    w, _ = worker
    with pytest.raises(WorkerError) as exc:
        w.call("filter", {"model": "inverse", "desired": np.zeros((5, 3))})
    assert exc.value.code == "bad_request"
    with pytest.raises(WorkerError) as exc:
        w.call("filter", {"model": "nonesuch", "desired": traj(20, seed=2)})
    assert exc.value.code == "unknown_model"
    first = w.pid
    os.kill(first, signal.SIGKILL)
    w._proc.join(timeout=5.0)  # dead: the next request starts a new child
    out = w.call("filter", {"model": "inverse", "desired": traj(20, seed=2)})
    assert out.shape == (20, 7) and w.pid != first


def test_a_request_past_its_deadline_is_ended_and_the_worker_comes_back(worker) -> None:
    w, _ = worker
    first = w.pid
    q_d = traj(20_000, seed=3)  # seconds of filtering: far past a 0.05 s deadline
    t0 = time.monotonic()
    with pytest.raises(WorkerError) as exc:
        w.call("filter", {"model": "inverse", "desired": q_d}, deadline_s=0.05)
    assert exc.value.code == "time_budget" and "0.05 s" in str(exc.value)
    assert time.monotonic() - t0 < 1.0  # ended at the deadline (+ the kill), not after the work
    # the replacement starts in the background: meanwhile requests are told busy at once
    deadline = time.monotonic() + 120.0
    while True:
        t0 = time.monotonic()
        try:
            out = w.call("filter", {"model": "inverse", "desired": q_d[:30]}, wait_s=0.1)
            break
        except WorkerError as busy:
            assert busy.code == "busy" and time.monotonic() - t0 < 1.0
            assert time.monotonic() < deadline, "the worker never came back"
            time.sleep(0.2)
    assert out.shape == (30, 7) and w.pid not in (None, first)
