"""Benchmarks of the inference service's logic, and of the live service over Zenoh.

    python -m services.inference.bench ilc --models runs/models --json
    python -m services.inference.bench inference --models runs/models --json
    python -m services.inference.bench zenoh --robot baxter --streams 4 --json   # live service
    python -m services.inference.bench floor --json       # the same round trip, no service

`ilc`: wall time for RNN + ILC (the default `IlcConfig`: Gauss-Newton) to converge on a
2500-step trajectory, its final error, and the same for the reference, 50 exact-adjoint
iterations (`seconds`, `error`, `reference.seconds`, `reference.error`; --no-reference skips
it; each after an untimed 300-step warm-up run, see `bench_ilc`).
`inference`: whole-trajectory BRNN filter time and per-sample streaming latency
in process. `zenoh`: per-sample round trip through a running service (publish q_d(t) ->
receive q_f(t - L)), p50/p99, for several concurrent streams, and their throughput. `floor`:
the same paced round trip through the router with no service in it (bench_transport_floor). Without
--models (or with no checkpoint there) the in-process benchmarks use untrained models of the
default architecture with a random output head (same cost per pass as trained ones; the ILC
iteration count differs).
Pure functions; the coordinator runs this module as a process (it must not import it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import threading
import time
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import zenoh

from services.inference.feedforward import StreamingFilter, brnn_filter
from services.inference.ilc import ADJOINTS, IlcConfig, run_ilc
from services.inference.models import ModelConfig, build_model
from services.inference.registry import ModelRegistry
from shared import keys
from shared.codec import decode, encode
from shared.messages import (
    FeedforwardResponse,
    FeedforwardSample,
    IlcRequest,
    InfoRequest,
    ModelInfo,
    StreamSample,
)
from shared.periodic import run_periodic
from shared.realtime import apply_realtime_priority, settle_heap
from shared.robot_description import load_arm
from shared.transport import (
    NoReply,
    RemoteError,
    add_zenoh_arguments,
    open_session,
    request,
    settings_from_args,
)


def demo_trajectory(N: int = 2500, seed: int = 0, rate_hz: float = 100.0) -> np.ndarray:
    """A multi-joint sinusoid about home within the joint limits, at rest at both ends,
    (N, 7) rad: the paper's test-trajectory shape."""
    arm = load_arm()
    rng = np.random.default_rng(seed)
    t = np.arange(N) / rate_hz
    span = np.minimum(arm.home - arm.lower, arm.upper - arm.home)
    amp = 0.3 * span * rng.uniform(0.5, 1.0, arm.dof)
    freq = rng.uniform(0.1, 0.4, arm.dof)  # Hz
    env = np.sin(np.pi * t / t[-1]) ** 2
    return arm.home + env[:, None] * amp * np.sin(2 * np.pi * freq * t[:, None])


MIN_SAMPLES, MAX_SAMPLES = 100, 60_000  # 1 s .. 10 min of a 100 Hz stream


def _percentiles_ms(seconds: list[float]) -> dict:
    a = np.asarray(seconds) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "samples": len(a),
    }


# What 50 exact-adjoint iterations reach: the yardstick of the fast default (issue 13)
REFERENCE_ILC = IlcConfig(adjoint="exact", max_iterations=50, tolerance=1e-4)


def bench_ilc(
    model: torch.nn.Module,
    q_d: np.ndarray,
    config: IlcConfig | None = None,
    warmup: bool = True,
) -> dict:
    """Time RNN + ILC to convergence; error per iteration (l2, rad), `error` the final one.
    `warmup`: one short run first, untimed: the first run in a process pays ~0.5 s CPU of
    one-time initialisation (allocator, FFT plans, autograd), which a running inference
    worker has long paid."""
    cfg = config or IlcConfig()
    if warmup:
        run_ilc(model, q_d[:300], config=replace(cfg, max_iterations=2))
    c0 = time.process_time()
    res = run_ilc(model, q_d, config=cfg)
    cpu = time.process_time() - c0
    passes = res.forward_passes + res.gradient_passes
    return {
        "samples": len(q_d),
        "seconds": res.seconds,
        "cpu_seconds": cpu,  # the steadier figure on a loaded machine
        "error": res.error_history[-1],
        "iterations": res.iterations,
        "error_history": res.error_history,
        "error_rms_rad": [e / np.sqrt(q_d.size) for e in res.error_history],
        "forward_passes": res.forward_passes,
        "jacobians": res.jacobians,
        "gradient_passes": res.gradient_passes,
        "seconds_per_pass": res.seconds / max(passes, 1),
        "converged": res.converged,
        "reason": res.reason,
        "torch_threads": torch.get_num_threads(),
        "warmup": warmup,
    }


def bench_filter(model: torch.nn.Module, q_d: np.ndarray, repeats: int = 3) -> dict:
    """Whole-trajectory BRNN filter wall time (one batched call), best and median of repeats."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        brnn_filter(model, q_d)
        times.append(time.perf_counter() - t0)
    return {"samples": len(q_d), "best_s": min(times), "median_s": statistics.median(times)}


def bench_stream_inprocess(
    model: torch.nn.Module, q_d: np.ndarray, fast: bool = True, warmup: int = 30
) -> dict:
    """Per-sample StreamingFilter.push latency (the compute part of the streaming path)."""
    f = StreamingFilter(model, fast=fast)
    times = []
    for t, x in enumerate(q_d):
        t0 = time.perf_counter()
        f.push(t, x)
        times.append(time.perf_counter() - t0)
    return {"fast_path": f.uses_fast_path, **_percentiles_ms(times[warmup:])}


class IlcLoad:
    """RNN + ILC requests back to back on the service while a stream runs (issue 11: the
    stream must never wait behind them)."""

    def __init__(self, session: zenoh.Session, robot: str, iterations: int = 5):
        self.session, self.robot, self.iterations = session, robot, iterations
        self.done = self.refused = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ilc-load", daemon=True)

    def _run(self) -> None:
        q_d = demo_trajectory(2500)
        while not self._stop.is_set():
            msg = IlcRequest(seq=self.done + 1, stamp=time.time(), desired=q_d,
                             max_iterations=self.iterations)  # fmt: skip
            try:
                request(self.session, keys.inference_ilc(self.robot), msg, FeedforwardResponse,
                        600.0)  # fmt: skip
                self.done += 1
            except (RemoteError, NoReply):
                self.refused += 1
                self._stop.wait(0.1)

    def __enter__(self) -> IlcLoad:
        self._thread.start()
        time.sleep(1.0)  # the first request is running when the stream starts
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=120.0)


def bench_stream_zenoh(
    session: zenoh.Session,
    robot: str,
    samples: int = 500,
    streams: int = 1,
    rate_hz: float = 100.0,
    timeout: float = 10.0,
) -> dict:
    """Round trip through a running inference service: for each output q_f(s), the time from
    publishing q_d(s + L) (the newest sample it needs) to receiving q_f(s). `streams` sessions
    run concurrently, each at `rate_hz` (0: as fast as possible, for throughput)."""
    info = request(session, keys.inference_info(robot), InfoRequest(), ModelInfo, timeout)
    if "inverse" not in info.models:
        raise RuntimeError(f"the inference service of robot {robot!r} has no inverse model")
    T = int(info.models["inverse"]["window"])
    L = T - 1 - T // 2
    q_d = demo_trajectory(samples)
    results: list[_StreamRun] = []

    def one(name: str) -> None:
        results.append(_one_stream(session, robot, name, q_d, L, rate_hz, timeout))

    names = [f"bench{uuid.uuid4().hex[:6]}{i}" for i in range(streams)]
    threads = [threading.Thread(target=one, args=(n,)) for n in names]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    rtt = [x for r in results for x in r.rtt]
    svc = [x for r in results for x in r.service_latency]
    received = sum(r.received for r in results)
    return {
        "streams": streams,
        "rate_hz": rate_hz,
        "window": T,
        "lookahead_samples": L,
        "received": received,
        "expected": streams * samples,
        "round_trip": _percentiles_ms(rtt) if rtt else {},
        "service_latency": _percentiles_ms(svc) if svc else {},
        "throughput_samples_per_s": received / max(max(r.elapsed for r in results), 1e-9),
        "missing_indices": [r.missing[:20] for r in results],  # per stream, first 20
    }


@dataclass
class _StreamRun:
    rtt: list[float]  # s, q_d(s + L) published -> q_f(s) received
    service_latency: list[float]  # s, as the service reports it (streamed outputs only)
    received: int
    elapsed: float  # s, first publish -> last q_f
    missing: list[int]  # indices never answered


def _one_stream(
    session: zenoh.Session,
    robot: str,
    name: str,
    q_d: np.ndarray,
    L: int,
    rate_hz: float,
    timeout: float,
) -> _StreamRun:
    """One stream session: publish q_d (paced by shared.periodic, or flat out), time q_f."""
    samples = len(q_d)
    sent: dict[int, float] = {}
    got: dict[int, float] = {}
    service_lat: dict[int, float] = {}
    done = threading.Event()

    # A Rust-side FIFO, drained by our thread: a Python callback would hold Zenoh's
    # receive thread while it waits for the GIL, and the router would drop samples.
    sub = session.declare_subscriber(
        keys.stream_feedforward(robot, name), zenoh.handlers.FifoChannel(4096)
    )

    def drain() -> None:
        for sample in sub:
            msg = decode(sample.payload.to_bytes(), FeedforwardSample)
            got[msg.index] = time.perf_counter()
            service_lat[msg.index] = msg.latency_s
            if len(got) >= samples:
                done.set()

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    pub = session.declare_publisher(
        keys.stream_desired(robot, name), priority=zenoh.Priority.REAL_TIME, express=True
    )
    time.sleep(0.3)  # let both declarations reach the router
    start = time.perf_counter()

    def send(_k: int = 0, _now: float = 0.0) -> bool:  # every sample once, in order
        t = len(sent)
        sent[t] = time.perf_counter()
        msg = StreamSample(seq=t, stamp=time.time(), position=q_d[t], end=t == samples - 1)
        pub.put(encode(msg))
        return len(sent) >= samples

    if rate_hz > 0:
        run_periodic(send, 1.0 / rate_hz, lambda: False)
    else:
        while not send():
            pass
    done.wait(timeout)
    elapsed = max(got.values(), default=start) - start
    sub.undeclare()
    reader.join(timeout=2.0)
    pub.undeclare()
    streamed = [s for s in got if s + L in sent]  # not the last L, flushed at the end at once
    rtt = [got[s] - sent[s + L] for s in streamed]
    missing = sorted(set(range(samples)) - set(got))
    svc = [service_lat[s] for s in streamed]
    return _StreamRun(rtt, svc, len(got), elapsed, missing)


def bench_transport_floor(
    session: zenoh.Session,
    echo: zenoh.Session,
    robot: str,
    samples: int = 1000,
    rate_hz: float = 100.0,
    size: int = 142,  # bytes: an encoded StreamSample
) -> dict:
    """The transport alone, paced like a stream: a sample from `session` through the router
    to `echo` (a second session, re-published from its drain thread as the service does) and
    back. No decoding, no model: the floor under `bench_stream_zenoh`'s round trip. Threads
    that sleep 10 ms between samples wake on a cold CPU; on this 2-core VM that costs
    ~0.15 ms per wake-up, which a back-to-back ping-pong never sees."""
    name = f"floor{uuid.uuid4().hex[:6]}"
    ping, pong = keys.bench_echo(robot, name, "ping"), keys.bench_echo(robot, name, "pong")
    rt = {"priority": zenoh.Priority.REAL_TIME, "express": True}
    back = echo.declare_publisher(pong, **rt)
    echo_sub = echo.declare_subscriber(ping, zenoh.handlers.RingChannel(256))
    sub = session.declare_subscriber(pong, zenoh.handlers.FifoChannel(4096))
    sent: list[float] = []
    got: dict[int, float] = {}

    def relay() -> None:
        for sample in echo_sub:
            back.put(sample.payload.to_bytes())

    def drain() -> None:
        for sample in sub:
            got[int.from_bytes(sample.payload.to_bytes()[:4], "little")] = time.perf_counter()

    threads = [threading.Thread(target=f, daemon=True) for f in (relay, drain)]
    for th in threads:
        th.start()
    pub = session.declare_publisher(ping, **rt)
    time.sleep(0.3)  # let the declarations reach the router
    pad = bytes(max(0, size - 4))

    def send(k: int, _now: float) -> bool:
        sent.append(time.perf_counter())
        pub.put(k.to_bytes(4, "little") + pad)
        return len(sent) >= samples

    run_periodic(send, 1.0 / rate_hz, lambda: False)
    time.sleep(0.2)
    for entity in (sub, echo_sub, pub, back):
        entity.undeclare()
    for th in threads:
        th.join(timeout=2.0)
    rtt = [got[k] - sent[k] for k in got if k < len(sent)]
    return {"rate_hz": rate_hz, "sent": len(sent), "received": len(got),
            "round_trip": _percentiles_ms(rtt) if rtt else {}}  # fmt: skip


def _models(models_dir: Path | None) -> tuple[torch.nn.Module, torch.nn.Module, str]:
    arm = load_arm()
    loaded = {}
    if models_dir is not None:
        registry = ModelRegistry(arm.fingerprint(), arm.dof)
        loaded = {n: m.model for n, m in registry.load(models_dir).models.items()}
    source = {n: "checkpoint" for n in loaded}
    for kind in ("forward", "inverse"):
        if kind not in loaded:
            torch.manual_seed(0)
            model = build_model(ModelConfig.default(kind, arm.dof)).eval()
            with torch.no_grad():  # a zero head would be the identity: nothing for ILC to do
                for prm in model.head.parameters():
                    prm.normal_(0.0, 0.1)
            loaded[kind] = model
            source[kind] = "untrained default architecture, random head"
    return loaded["forward"], loaded["inverse"], json.dumps(source)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.inference.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("what", choices=["ilc", "inference", "zenoh", "floor"])
    p.add_argument("--models", type=Path, default=None, help="checkpoint directory")
    p.add_argument("--robot", default=keys.DEFAULT_ROBOT)
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--streams", type=int, default=1)
    p.add_argument("--rate", type=float, default=100.0, help="Hz per stream (0: flat out)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--adjoint", choices=ADJOINTS, default=IlcConfig.adjoint,
                   help="ILC variant of the timed (fast default) run")  # fmt: skip
    p.add_argument(
        "--no-reference", action="store_true", help="ilc: skip the 50-iteration exact reference"
    )
    p.add_argument("--ilc-load", action="store_true",
                   help="zenoh: RNN + ILC requests back to back while streaming")  # fmt: skip
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO for this client (0: off)")  # fmt: skip
    p.add_argument("--json", action="store_true")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> None:
    p = _parser()
    args = p.parse_args(argv)
    if not MIN_SAMPLES <= args.samples <= MAX_SAMPLES:
        p.error(f"--samples must be {MIN_SAMPLES}..{MAX_SAMPLES}, got {args.samples}")
    torch.set_num_threads(args.threads)
    apply_realtime_priority(args.rt_priority)  # before the sessions: their threads inherit it
    if args.what == "floor":
        out = _floor(args)
    elif args.what == "zenoh":
        out = _zenoh(args)
    else:
        out = _in_process(args)
    print(json.dumps(out, indent=None if args.json else 2))


def _floor(args: argparse.Namespace) -> dict:
    settings = settings_from_args(args)
    with (
        contextlib.closing(open_session(settings)) as a,
        contextlib.closing(open_session(settings)) as b,
    ):
        settle_heap()
        return bench_transport_floor(a, b, args.robot, args.samples, args.rate)


def _zenoh(args: argparse.Namespace) -> dict:
    session = open_session(settings_from_args(args))
    settle_heap()  # torch is imported: a full collection mid-stream would be ~0.1 s
    try:
        load = IlcLoad(session, args.robot) if args.ilc_load else contextlib.nullcontext()
        with load:
            out = bench_stream_zenoh(session, args.robot, args.samples,
                                     args.streams, args.rate)  # fmt: skip
        if args.ilc_load:
            out["ilc_requests_during"] = {"completed": load.done, "refused": load.refused}
        return out
    finally:
        session.close()


def _in_process(args: argparse.Namespace) -> dict:
    """`ilc` (with the exact reference unless --no-reference) or `inference` (filter, stream)."""
    forward, inverse, source = _models(args.models)
    q_d = demo_trajectory(args.samples)
    if args.what != "ilc":
        return {
            "models": json.loads(source),
            "filter": bench_filter(inverse, q_d),
            "stream_fast": bench_stream_inprocess(inverse, q_d[:1000]),
            "stream_torch": bench_stream_inprocess(inverse, q_d[:1000], fast=False),
        }
    fast = bench_ilc(forward, q_d, IlcConfig(adjoint=args.adjoint))
    top = ("seconds", "cpu_seconds", "error", "iterations", "gradient_passes",
           "forward_passes", "jacobians")  # fmt: skip
    out = {"models": json.loads(source), **{k: fast[k] for k in top}, "ilc": fast}
    if not args.no_reference:
        ref = bench_ilc(forward, q_d, REFERENCE_ILC)
        out["reference"] = {k: ref[k] for k in top} | {"config": asdict(REFERENCE_ILC)}
        out["reference"]["error_history"] = ref["error_history"]
        out["error_vs_reference"] = fast["error"] / ref["error"] - 1.0
    return out


if __name__ == "__main__":
    main()
