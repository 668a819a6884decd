"""The inference service over real Zenoh: a router here, the service in its own process."""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from inference_fixtures import random_model, write_checkpoint
from inference_fixtures import smooth_trajectory as traj

from services.inference.feedforward import brnn_filter
from services.inference.ilc import model_gradient
from services.inference.models import load_checkpoint
from shared import keys
from shared.codec import decode, encode
from shared.messages import (
    FeedforwardResponse,
    FeedforwardSample,
    FilterRequest,
    GradientRequest,
    IlcProgress,
    IlcRequest,
    InfoRequest,
    ModelInfo,
    ReloadRequest,
    StreamSample,
)
from shared.robot_description import load_arm
from shared.transport import (
    RemoteError,
    Router,
    ZenohSettings,
    free_port,
    open_session,
    request,
    wait_for_service,
)

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[1]
ROBOT, EMPTY = "inftest", "infempty"
FP = load_arm().fingerprint()
T = 10


def start_service(endpoint: str, robot: str, models: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.inference", "--robot", robot, "--models", str(models),
           "--connect", endpoint, "--threads", "1", "--instance", "t"]  # fmt: skip
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    models = tmp_path_factory.mktemp("models")
    write_checkpoint(models / "forward.pt", random_model("forward", window=T, seed=1), FP)
    write_checkpoint(models / "inverse.pt", random_model("inverse", window=T, seed=2), FP)
    empty = tmp_path_factory.mktemp("empty")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(endpoint)
    procs = []
    session = None
    try:
        procs = [start_service(endpoint, ROBOT, models), start_service(endpoint, EMPTY, empty)]
        session = open_session(ZenohSettings(connect=(endpoint,)))
        wait_for_service(session, "inference", ROBOT, timeout=60)
        wait_for_service(session, "inference", EMPTY, timeout=60)
        yield session, models, tmp_path_factory
    finally:
        if session is not None:
            session.close()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        router.close()


def ask(session, key, msg, cls, timeout=30.0):
    return request(session, key, msg, cls, timeout=timeout)


def local(models: Path, name: str):
    return load_checkpoint(models / f"{name}.pt", FP)[0]


def test_info_filter_and_gradient_match_in_process(net):
    session, models, _ = net
    info = ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo)
    assert set(info.models) == {"forward", "inverse"} and info.models["inverse"]["window"] == T
    q_d = traj(np.random.default_rng(0), 80)
    rep = ask(
        session, keys.inference_filter(ROBOT), FilterRequest(1, 0.0, q_d), FeedforwardResponse
    )
    np.testing.assert_allclose(
        rep.feedforward, brnn_filter(local(models, "inverse"), q_d), atol=1e-6
    )
    assert rep.model_fingerprint == info.models["inverse"]["fingerprint"]
    err = np.random.default_rng(1).normal(size=q_d.shape)
    rep = ask(session, keys.inference_gradient(ROBOT), GradientRequest(2, 0.0, q_d, err),
              FeedforwardResponse)  # fmt: skip
    np.testing.assert_allclose(rep.feedforward, model_gradient(local(models, "forward"), q_d, err),
                               atol=1e-5)  # fmt: skip


def test_ilc_reports_progress_and_reduces_error(net):
    session, _, _ = net
    got: list[IlcProgress] = []
    sub = session.declare_subscriber(
        keys.ilc_progress(ROBOT, "req1"),
        lambda s: got.append(decode(s.payload.to_bytes(), IlcProgress)),
    )
    try:
        time.sleep(0.3)  # let the subscription reach the router
        q_d = traj(np.random.default_rng(2), 120)
        req = IlcRequest(3, 0.0, q_d, max_iterations=20, tolerance=1e-3, request_id="req1")
        rep = ask(session, keys.inference_ilc(ROBOT), req, FeedforwardResponse)
        time.sleep(0.3)
    finally:
        sub.undeclare()
    hist = rep.error_history
    assert len(hist) >= 2 and all(b < a for a, b in itertools.pairwise(hist))
    assert rep.feedforward.shape == q_d.shape and rep.seconds > 0
    assert [p.iteration for p in got] == list(range(len(hist)))
    np.testing.assert_allclose([p.error for p in got], hist)


def test_bad_requests_are_refused_and_service_keeps_serving(net):
    session, _, _ = net
    q_d = traj(np.random.default_rng(3), 40)
    cases = [
        (keys.inference_filter(ROBOT), FilterRequest(1, 0.0, q_d[: T - 1]), "bad_request", "T=10"),
        (keys.inference_filter(ROBOT), FilterRequest(1, 0.0, q_d[:, :6]), "decode_error", "J=7"),
        (keys.inference_filter(ROBOT), FilterRequest(1, 0.0, q_d, model="nope"), "unknown_model",
         "unknown model"),
        (keys.inference_ilc(ROBOT), IlcRequest(1, 0.0, q_d, max_iterations=10**6), "bad_request",
         "max_iterations"),
        (keys.inference_ilc(ROBOT), IlcRequest(1, 0.0, q_d, request_id="a/b"), "bad_request",
         "request id"),
    ]  # fmt: skip
    nan = q_d.copy()
    nan[5, 1] = np.nan
    cases.append((keys.inference_filter(ROBOT), FilterRequest(1, 0.0, nan), "decode_error", "NaN"))
    for key, msg, code, text in cases:
        with pytest.raises(RemoteError) as exc:
            ask(session, key, msg, FeedforwardResponse)
        assert exc.value.code == code and text in exc.value.message, exc.value
    assert ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models


def test_service_without_models_starts_and_refuses_clearly(net):
    session, _, _ = net
    assert ask(session, keys.inference_info(EMPTY), InfoRequest(), ModelInfo).models == {}
    q_d = traj(np.random.default_rng(4), 40)
    with pytest.raises(RemoteError) as exc:
        ask(session, keys.inference_filter(EMPTY), FilterRequest(1, 0.0, q_d), FeedforwardResponse)
    assert exc.value.code == "unknown_model" and "flextrack train inverse" in exc.value.message


def run_stream(session, robot: str, name: str, q: np.ndarray, out: dict) -> None:
    pub = session.declare_publisher(keys.stream_desired(robot, name),
                                    congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
    time.sleep(0.2)
    for t, x in enumerate(q):
        pub.put(encode(StreamSample(seq=t, stamp=time.time(), position=x, end=t == len(q) - 1)))
        time.sleep(0.003)
    pub.undeclare()


def test_streams_per_session_equal_the_batch_filter(net):
    session, models, _ = net
    rng = np.random.default_rng(5)
    streams = {"s1": traj(rng, 60), "s2": traj(rng, 45)}
    received: dict[str, dict[int, FeedforwardSample]] = {n: {} for n in streams}
    subs = []
    for n in streams:

        def on(sample, n=n):
            msg = decode(sample.payload.to_bytes(), FeedforwardSample)
            received[n][msg.index] = msg

        subs.append(session.declare_subscriber(keys.stream_feedforward(ROBOT, n), on))
    time.sleep(0.3)
    threads = [threading.Thread(target=run_stream, args=(session, ROBOT, n, q, received[n]))
               for n, q in streams.items()]  # fmt: skip
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(
        len(received[n]) < len(q) for n, q in streams.items()
    ):
        time.sleep(0.05)
    for s in subs:
        s.undeclare()
    inv = local(models, "inverse")
    for n, q in streams.items():
        assert sorted(received[n]) == list(range(len(q))), n
        got = np.array([received[n][i].feedforward for i in range(len(q))])
        np.testing.assert_allclose(got, brnn_filter(inv, q), atol=2e-5)
        assert all(received[n][i].latency_s > 0 for i in range(len(q)))


def test_reload_swaps_models_and_refuses_foreign_checkpoints(net):
    session, _models, factory = net
    before = ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models
    other = factory.mktemp("other")
    write_checkpoint(other / "inverse.pt", random_model("inverse", window=T, seed=9), FP)
    info = ask(session, keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, str(other)), ModelInfo)
    assert set(info.models) == {"inverse"}
    assert info.models["inverse"]["fingerprint"] != before["inverse"]["fingerprint"]
    foreign = factory.mktemp("foreign")
    write_checkpoint(foreign / "forward.pt", random_model("forward", window=T), "another-arm")
    with pytest.raises(RemoteError) as exc:
        ask(session, keys.inference_reload(ROBOT), ReloadRequest(2, 0.0, str(foreign)), ModelInfo)
    assert exc.value.code == "unknown_model" and "fingerprint" in exc.value.message
    with pytest.raises(RemoteError, match="does not exist"):
        ask(session, keys.inference_reload(ROBOT), ReloadRequest(3, 0.0, "/nonexistent"), ModelInfo)
    # refused reloads keep the current set; an empty request reloads the start directory
    assert ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models == info.models
    info = ask(session, keys.inference_reload(ROBOT), ReloadRequest(4, 0.0), ModelInfo)
    assert info.models == before
