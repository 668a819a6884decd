"""The inference service: its handlers with a fake node, then the real process over Zenoh
(a router here, the service in its own process)."""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from fakes.inference import random_model, write_checkpoint
from fakes.inference import smooth_trajectory as traj
from fakes.node import FakeNode

from services.inference.bench import bench_stream_zenoh, bench_transport_floor
from services.inference.feedforward import brnn_filter
from services.inference.fit_check import Promise, check_fit
from services.inference.ilc import model_gradient
from services.inference.linear import LinearInverse
from services.inference.models import ModelConfig, load_checkpoint
from services.inference.registry import ModelRegistry
from services.inference.service import InferenceConfig, InferenceService
from shared import keys
from shared.codec import decode, encode
from shared.feedforward_mode import LinearFilter
from shared.messages import (
    FeedforwardResponse,
    FeedforwardSample,
    FilterRequest,
    FitReply,
    FitRequest,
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
    RequestRejected,
    ZenohSettings,
    open_session,
    request,
    wait_for_service,
)

REPO = Path(__file__).resolve().parents[1]
ROBOT, EMPTY = "inftest", "infempty"
FP = load_arm().fingerprint()
T = 10


# --- handlers with a fake node (no Zenoh) --------------------------------------------------


def core(models: Path, timeout: float = 60.0):
    registry = ModelRegistry(FP, 7)
    registry.load(models)
    node = FakeNode()
    cfg = InferenceConfig(robot=ROBOT, models_dir=models, session_timeout_s=timeout)
    return InferenceService(node, cfg, registry), node, registry


def sample(t: int, x: np.ndarray, **kw) -> StreamSample:
    return StreamSample(seq=t, stamp=0.0, position=x, **kw)


def test_stream_sessions_models_and_expiry_without_zenoh(tmp_path):
    empty = tmp_path / "none"
    empty.mkdir()
    svc, node, registry = core(empty, timeout=0.05)
    q = traj(np.random.default_rng(9), 30)
    key = keys.stream_desired(ROBOT, "a")
    svc.handle_stream(sample(0, q[0]), key)  # no model: dropped, nothing declared
    assert node.publishers == [] and node.outputs == []
    write_checkpoint(tmp_path / "inverse.pt", random_model("inverse", window=T, seed=3), FP)
    registry.load(tmp_path)
    for t, x in enumerate(q):
        svc.handle_stream(sample(t, x, end=t == len(q) - 1), key)
    out = {m.index: m for k, m in node.messages(FeedforwardSample)}
    assert sorted(out) == list(range(30))
    assert {k for k, _ in node.outputs} == {keys.stream_feedforward(ROBOT, "a")}
    inv = registry.get("inverse").model
    np.testing.assert_allclose(
        [out[i].feedforward for i in range(30)], brnn_filter(inv, q), atol=2e-5
    )
    # a reload between streams: the session's next stream uses the new model
    write_checkpoint(tmp_path / "inverse.pt", random_model("inverse", window=T, seed=4), FP)
    registry.load(tmp_path)
    node.outputs.clear()
    for t, x in enumerate(q):
        svc.handle_stream(sample(t, x, reset=t == 0, end=t == len(q) - 1), key)
    got = np.array(
        [
            m.feedforward
            for _, m in sorted(node.messages(FeedforwardSample), key=lambda km: km[1].index)
        ]
    )
    np.testing.assert_allclose(got, brnn_filter(registry.get("inverse").model, q), atol=2e-5)
    # an idle session is closed when another one opens
    time.sleep(0.1)
    svc.handle_stream(sample(0, q[0]), keys.stream_desired(ROBOT, "b"))
    assert node.publishers[0].undeclared and set(svc._sessions) == {"b"}


def test_handlers_reject_bad_requests_without_zenoh(tmp_path):
    write_checkpoint(tmp_path / "forward.pt", random_model("forward", window=T), FP)
    svc, _, _ = core(tmp_path)
    q = traj(np.random.default_rng(10), 30)
    with pytest.raises(RequestRejected, match="no 'inverse' model loaded") as exc:
        svc.handle_filter(FilterRequest(1, 0.0, q))
    assert exc.value.code == "unknown_model"
    with pytest.raises(RequestRejected, match="'forward' is for ILC"):
        svc.handle_filter(FilterRequest(1, 0.0, q, model="forward"))
    with pytest.raises(RequestRejected, match="at least T=10"):
        svc.handle_gradient(GradientRequest(1, 0.0, q[:5], q[:5]))
    with pytest.raises(RequestRejected, match="tolerance"):
        svc.handle_ilc(IlcRequest(1, 0.0, q, tolerance=-1.0))
    rep = svc.handle_ilc(IlcRequest(1, 0.0, q, max_iterations=3))
    assert rep.feedforward.shape == q.shape and len(rep.error_history) <= 4


# --- the real process over Zenoh -----------------------------------------------------------


def start_service(endpoint: str, robot: str, models: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.inference", "--robot", robot, "--models", str(models),
           "--models-root", str(models.parent),
           "--connect", endpoint, "--threads", "1", "--instance", "t"]  # fmt: skip
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.fixture(scope="module")
def net(tmp_path_factory, module_router):
    models = tmp_path_factory.mktemp("models")
    write_checkpoint(models / "forward.pt", random_model("forward", window=T, seed=1), FP)
    write_checkpoint(models / "inverse.pt", random_model("inverse", window=T, seed=2), FP)
    empty = tmp_path_factory.mktemp("empty")
    endpoint = module_router.endpoint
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


def ask(session, key, msg, cls, timeout=30.0):
    return request(session, key, msg, cls, timeout=timeout)


def local(models: Path, name: str):
    return load_checkpoint(models / f"{name}.pt", FP)[0]


@pytest.mark.integration
def test_info_filter_and_gradient_match_in_process(net):
    session, models, _ = net
    info = ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo)
    assert set(info.models) == {"forward", "inverse"} and info.models["inverse"]["window"] == T
    assert info.models["inverse"]["lookahead"] == T - 1 - T // 2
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


@pytest.mark.integration
def test_the_fit_query_matches_the_check_in_process(net):
    """Over Zenoh, the fit check of each loaded model is check_fit's; a run too short to judge
    is refused in one line and the service goes on answering."""
    session, models, _ = net
    rng = np.random.default_rng(7)
    q_c = traj(rng, 300)
    q = q_c + rng.normal(0.0, 1e-3, q_c.shape)
    rep = ask(session, keys.inference_fit(ROBOT), FitRequest(1, 0.0, q_c, q), FitReply)
    assert set(rep.fits) == {"forward", "inverse"} and rep.skipped == {}
    for name in ("forward", "inverse"):
        model, meta = load_checkpoint(models / f"{name}.pt", FP)
        want = check_fit(model, Promise.of(meta), q_c, q)
        assert rep.fits[name]["ratio"] == pytest.approx(want.ratio, rel=1e-4)
        assert rep.fits[name]["fits"] is want.fits is False  # random weights: nothing fits
    with pytest.raises(RemoteError, match="too short"):
        ask(session, keys.inference_fit(ROBOT), FitRequest(2, 0.0, q_c[:50], q[:50]), FitReply)
    assert ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models


@pytest.mark.integration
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


@pytest.mark.integration
def test_a_request_at_the_caps_takes_at_most_the_budget_and_info_still_answers(net):
    """No single request occupies the service for more than request_budget_s (5 s): an ILC
    of N = max_samples at the work cap stops in time (flagged if it ran out), and info is
    answered meanwhile."""
    session, _, _ = net
    cfg = InferenceConfig(robot=ROBOT, models_dir=Path())
    n = cfg.max_samples
    q_d = traj(np.random.default_rng(6), n)
    req = IlcRequest(1, 0.0, q_d, max_iterations=cfg.max_ilc_work // n, tolerance=0.0)
    info_s: list[float] = []
    done = threading.Event()

    def probe() -> None:
        while not done.wait(0.2):
            t0 = time.monotonic()
            ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo, timeout=3.0)
            info_s.append(time.monotonic() - t0)

    prober = threading.Thread(target=probe)
    prober.start()
    t0 = time.monotonic()
    try:
        rep = ask(session, keys.inference_ilc(ROBOT), req, FeedforwardResponse)
    finally:
        seconds = time.monotonic() - t0
        done.set()
        prober.join()
    # + transport of 2 x 1.1 MB on a loaded host; the service's own clock says rep.seconds
    assert rep.seconds <= cfg.request_budget_s and seconds < cfg.request_budget_s + 1.0
    assert rep.stopped in ("", "time_budget") and rep.feedforward.shape == q_d.shape
    assert len(rep.error_history) - 1 <= req.max_iterations
    assert info_s and max(info_s) < 1.0  # answered throughout (loose: a loaded host)


@pytest.mark.integration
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


@pytest.mark.integration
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


@pytest.mark.integration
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
    # an ILC request in flight at the same time must not stop the streams
    ilc = IlcRequest(9, 0.0, traj(rng, 1500), max_iterations=8, tolerance=0.0)
    ilc_reply: list = []
    threads.append(threading.Thread(target=lambda: ilc_reply.append(
        ask(session, keys.inference_ilc(ROBOT), ilc, FeedforwardResponse))))  # fmt: skip
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert ilc_reply and ilc_reply[0].feedforward.shape == (1500, 7)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(
        len(received[n]) < len(q) for n, q in streams.items()
    ):
        time.sleep(0.05)
    for s in subs:
        s.undeclare()
    inv = local(models, "inverse")
    for n, q in streams.items():
        # The client publishes with BLOCK, so the service sees every q_d and its outputs are
        # exactly the batch filter's; its real-time publisher drops rather than queues, so on
        # a loaded machine a rare q_f may not arrive: tolerate a few, never a wrong value.
        idx = sorted(received[n])
        assert len(idx) >= 0.75 * len(q) and set(idx) <= set(range(len(q))), n
        got = np.array([received[n][i].feedforward for i in idx])
        np.testing.assert_allclose(got, brnn_filter(inv, q)[idx], atol=2e-5)
        assert all(received[n][i].latency_s > 0 for i in idx)


@pytest.mark.integration
def test_reload_swaps_models_and_refuses_foreign_checkpoints(net):
    session, models, factory = net

    def reload(spec: str = "") -> ModelInfo:
        return ask(session, keys.inference_reload(ROBOT), ReloadRequest(1, 0.0, spec), ModelInfo)

    before = ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models
    other = factory.mktemp("other")  # a sibling of the start directory: inside the root
    write_checkpoint(other / "inverse.pt", random_model("inverse", window=T, seed=9), FP)
    # a reload that would leave "forward" without a model is refused; nothing changes
    with pytest.raises(RemoteError, match="no forward model and would unload") as exc:
        reload(str(other))
    assert exc.value.code == "unknown_model"
    write_checkpoint(other / "forward.pt", random_model("forward", window=T, seed=8), FP)
    info = reload(other.name)  # by model-set name, relative to the root
    assert set(info.models) == {"forward", "inverse"}
    assert info.models["inverse"]["fingerprint"] != before["inverse"]["fingerprint"]
    foreign = factory.mktemp("foreign")
    write_checkpoint(foreign / "forward.pt", random_model("forward", window=T), "another-arm")
    with pytest.raises(RemoteError) as exc:
        reload(str(foreign))
    assert exc.value.code == "unknown_model" and "fingerprint" in exc.value.message
    with pytest.raises(RemoteError, match="no forward or inverse model"):
        reload(str(factory.mktemp("nothing")))
    # nothing outside the models root: absolute, traversal, or a symlink that leads out
    link = models.parent / "escape"
    link.symlink_to("/tmp", target_is_directory=True)
    for spec in ("/nonexistent", "/tmp", str(models / ".." / ".." / ".."), str(link), "../x"):
        with pytest.raises(RemoteError, match="outside the models root"):
            reload(spec)
    with pytest.raises(RemoteError, match="does not exist"):
        reload("no_such_set")
    # refused reloads keep the current set; an empty request reloads the start directory
    assert ask(session, keys.inference_info(ROBOT), InfoRequest(), ModelInfo).models == info.models
    assert reload().models == before


@pytest.mark.integration
def test_zenoh_stream_benchmark_runs_concurrent_streams(net):
    session, _, _ = net
    out = bench_stream_zenoh(session, ROBOT, samples=60, streams=3, rate_hz=100.0)
    # Real-time publishers drop rather than queue when the CPU is starved (see the report's
    # numbers): this checks the helper's bookkeeping, not the machine's load.
    assert out["expected"] == 180 and 0 < out["received"] <= 180
    assert out["lookahead_samples"] == 4 and 0 < out["round_trip"]["samples"] <= out["received"]
    assert out["round_trip"]["p50_ms"] <= out["round_trip"]["p99_ms"]
    assert out["throughput_samples_per_s"] > 0


def test_request_size_caps_and_busy_refusals_without_zenoh(tmp_path):
    write_checkpoint(tmp_path / "forward.pt", random_model("forward", window=T, seed=1), FP)
    write_checkpoint(tmp_path / "inverse.pt", random_model("inverse", window=T, seed=2), FP)
    registry = ModelRegistry(FP, 7)
    registry.load(tmp_path)
    cfg = InferenceConfig(robot=ROBOT, models_dir=tmp_path, max_samples=100, max_ilc_work=1000)
    svc = InferenceService(FakeNode(), cfg, registry)
    long = traj(np.random.default_rng(3), 101)
    with pytest.raises(RequestRejected, match="at most 100 per request"):
        svc.handle_filter(FilterRequest(1, 0.0, long))
    with pytest.raises(RequestRejected, match="at most 100 per request"):
        svc.handle_gradient(GradientRequest(1, 0.0, long, long))
    q = long[:50]
    with pytest.raises(RequestRejected, match="cap of 1000"):
        svc.handle_ilc(IlcRequest(1, 0.0, q, max_iterations=21))
    # a request that finds the compute slot taken is told busy within busy_wait_s
    with svc.worker._slot.hold("ilc", wait_s=None):
        t0 = time.monotonic()
        with pytest.raises(RequestRejected, match="busy: computing ilc for") as exc:
            svc.handle_filter(FilterRequest(1, 0.0, q))
        assert exc.value.code == "busy" and time.monotonic() - t0 < 0.5
    assert svc.handle_filter(FilterRequest(1, 0.0, q)).feedforward.shape == q.shape
    # an ILC out of time answers with its best u so far, flagged
    cfg = InferenceConfig(robot=ROBOT, models_dir=tmp_path, ilc_time_budget_s=1e-9)
    rep = InferenceService(FakeNode(), cfg, registry).handle_ilc(IlcRequest(1, 0.0, q))
    assert rep.stopped == "time_budget" and len(rep.error_history) == 1
    np.testing.assert_allclose(rep.feedforward, q, atol=1e-6)  # 0 iterations: u0 = q_d
    assert svc.handle_ilc(IlcRequest(1, 0.0, q, max_iterations=1)).stopped == ""
    with pytest.raises(ValueError, match="ilc_time_budget_s"):
        InferenceConfig(robot=ROBOT, models_dir=tmp_path, ilc_time_budget_s=5.0)


@pytest.mark.integration
def test_transport_floor_round_trips_through_the_router(module_router):
    settings = ZenohSettings(connect=(module_router.endpoint,))
    a, b = open_session(settings), open_session(settings)
    try:
        out = bench_transport_floor(a, b, ROBOT, samples=50, rate_hz=200.0)
    finally:
        a.close()
        b.close()
    assert out["sent"] == 50 and 0 < out["received"] <= 50
    rt = out["round_trip"]
    assert 0 < rt["p50_ms"] <= rt["p99_ms"] <= rt["max_ms"] and rt["samples"] == out["received"]


def test_linear_filter_handler_serves_the_loaded_fir_without_zenoh(tmp_path):
    """handle_linear_filter: the loaded linear model as the robot's LinearFilter (same q_f on
    a window); no linear model loaded is one clear refusal."""
    svc, _, _ = core(tmp_path)
    with pytest.raises(RequestRejected, match="linear") as exc:
        svc.handle_linear_filter(InfoRequest())
    assert exc.value.code == "unknown_model"
    torch.manual_seed(3)
    cfg = ModelConfig("linear", 7, T, hidden=1, layers=1, dropout=0.0, linear_skip=True)
    model = LinearInverse(cfg)
    with torch.no_grad():
        model.fir.weight.normal_(0.0, 0.02)
        model.fir.bias.normal_(0.0, 0.01)
        model.in_mean.normal_(0.0, 0.5)
    write_checkpoint(tmp_path / "linear.pt", model, FP)
    svc, _, _ = core(tmp_path)
    msg = svc.handle_linear_filter(InfoRequest())
    linear = LinearFilter.from_message(msg, 7)
    assert linear is not None and msg.model.startswith("linear ")
    window = traj(np.random.default_rng(4), T)
    with torch.no_grad():
        expected = model(torch.as_tensor(window[None], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(linear.apply(window), expected, atol=1e-10)
