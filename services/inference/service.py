"""The inference service's logic, wired to a Node (see __main__ for the process).

Endpoints (all under flextrack/<robot>/inference/, see shared/keys.py):
- filter    FilterRequest   -> FeedforwardResponse   q_f = BRNN(q_d), whole trajectory
- ilc       IlcRequest      -> FeedforwardResponse   RNN + ILC; IlcProgress per iteration on
                                                     ilc/progress/<request_id>
- gradient  GradientRequest -> FeedforwardResponse   adjoint of the forward model at `command`
                                                     applied to `error` (feedforward = gradient)
- fit       FitRequest      -> FitReply              do the loaded models still fit a run of the
                                                     robot? (fit_check.py: prediction error vs
                                                     each model's test set)
- reload    ReloadRequest   -> ModelInfo             reload checkpoints without a restart
- info      InfoRequest     -> ModelInfo
- stream/<session>/desired  StreamSample  -> stream/<session>/feedforward  FeedforwardSample

The stream has its own subscriber thread; filter, ILC and gradient run in a child process
(services/inference/worker.py, one request at a time), so a seconds-long ILC never holds the
GIL the 100 Hz stream needs. Bad requests raise RequestRejected (-> ErrorReply); the service
keeps serving.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from services.inference.feedforward import StreamingFilter
from services.inference.ilc import TIME_BUDGET, IlcConfig
from services.inference.kind_registry import describe_kinds, get_kind, kind_names
from services.inference.linear import filter_taps
from services.inference.registry import LoadedModel, ModelRegistry, ModelUnavailable
from services.inference.worker import ComputeWorker, LocalCompute, WorkerError
from shared import keys
from shared.codec import encode
from shared.messages import (
    FeedforwardFilter,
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
    now,
)
from shared.realtime import settle_heap
from shared.transport import Node, RequestRejected

log = logging.getLogger("flextrack.inference")
REPLY_MARGIN_S = 0.3  # of a request's budget, kept for encoding and sending the reply
# Per stream session: 3x its 100 Hz (a stalled client catches up at 3x, after a burst of 30).
# Profiled under a 5000 msg/s flood on one session: at the default 1000/s the filter steps of
# the flooded session held the GIL half the time; here a flood costs at most 300 steps/s.
STREAM_RATE_LIMIT_HZ = 300.0
# ILC line search: alpha ~ 1 for a residual forward model; a continuation's step can only have
# grown by the parabola fits' bounded factors, so 1e3 is far above any honest request.
MAX_INITIAL_STEP = 1e3


@dataclass(frozen=True)
class InferenceConfig:
    """How the service runs; read once from the command line."""

    robot: str  # robot id: the key prefix flextrack/<robot>/
    models_dir: Path  # where forward.pt / inverse.pt are (re)loaded from
    models_root: Path | None = None  # reload only from here or below (default: models_dir)
    max_ilc_iterations: int = 200  # refuse requests above this: bounds one request's time
    max_samples: int = 20_000  # N cap of filter/gradient/ILC (200 s at 100 Hz; the studies
    # use 2500): bounds memory and the time of one request. Measured at N = 30,000 on the
    # loaded 2-core host (load 4.6, paper-size models, 1 thread): filter 3.5 s, gradient 4.2 s,
    # too close to request_budget_s; 20,000 keeps both near 3 s there
    max_ilc_work: int = 250_000  # N x max_iterations cap: twice the paper's 2500 x 50
    request_budget_s: float = 5.0  # no request holds the compute worker longer: one still
    # running then is ended (the worker is killed and restarts) with code "time_budget"
    ilc_time_budget_s: float = 4.0  # an ILC stops before this with its best u so far
    # (FeedforwardResponse.stopped = "time_budget"), inside request_budget_s
    busy_wait_s: float = 0.1  # a request finding the compute worker busy this long: "busy"
    ilc_adjoint: str = IlcConfig.adjoint  # "gauss-newton"; "exact" (autograd VJP, steepest
    # descent) or "lti" (the paper's time-reversed LTI adjoint) for comparison. bench ilc
    # (2500 steps, paper-scale model): Gauss-Newton 0.66 s to error 0.044 rad, 50 exact
    # iterations 23 s to 0.217
    ilc_floor: float = IlcConfig.floor  # rad RMS: ILC stops below this model-predicted error
    fit_threshold: float = 0.0  # a model whose fit figure on a run (worst joint's prediction
    # error over its test set's, over the allowance for the run's speed) is over this no
    # longer fits; 0: fit_check.MARGIN (docs/results/adaptation/fit_check.md)
    max_fit_samples: int = 3000  # N cap of a fit check (30 s at 100 Hz: a study's 25 s run;
    # a client sends the tail of a longer run)
    max_fit_work: int = 6000  # N x models cap of one fit check. Measured (1 torch thread,
    # loaded host, speed index 1.55 s, load 10.9): the three paper-scale models on 2500
    # samples 3.2 s together, on 6000 samples 6.5 s; 6000 sample-models ~2.6 s, inside
    # request_budget_s (the coordinator asks one model at a time)
    session_timeout_s: float = 60.0  # a stream silent this long is forgotten (client gone)
    max_sessions: int = 64  # concurrent stream sessions; more are refused (logged)

    def __post_init__(self) -> None:
        if not 0 < self.ilc_time_budget_s < self.request_budget_s - REPLY_MARGIN_S:
            raise ValueError(
                f"need 0 < ilc_time_budget_s < request_budget_s - {REPLY_MARGIN_S} s, got "
                f"{self.ilc_time_budget_s} and {self.request_budget_s}"
            )


@dataclass
class _Session:
    filter: StreamingFilter
    model: LoadedModel
    publisher: zenoh.Publisher
    last_seen: float = field(default_factory=time.monotonic)


class InferenceService:
    """Handlers for every endpoint; `declare()` wires them to the node."""

    def __init__(
        self,
        node: Node,
        config: InferenceConfig,
        registry: ModelRegistry,
        worker: ComputeWorker | LocalCompute | None = None,
    ) -> None:
        self.node, self.config, self.registry = node, config, registry
        # whole-trajectory work: a child process in the service; in-process without one
        self.worker = worker if worker is not None else LocalCompute(registry)
        self.joints = registry.joints
        self._sessions: dict[str, _Session] = {}
        self._warned_no_model: set[str] = set()

    # wiring ------------------------------------------------------------------------------
    def declare(self) -> None:
        r, dims = self.config.robot, {"J": self.joints}
        self.node.serve(keys.inference_filter(r), FilterRequest, self.handle_filter, dims)
        self.node.serve(keys.inference_ilc(r), IlcRequest, self.handle_ilc, dims)
        self.node.serve(keys.inference_gradient(r), GradientRequest, self.handle_gradient, dims)
        self.node.serve(keys.inference_fit(r), FitRequest, self.handle_fit, dims)
        self.node.serve(keys.inference_reload(r), ReloadRequest, self.handle_reload)
        # info is read-only: a flood of info queries costs a cached reply each (20 ms old at
        # most), and a deep ring keeps a legitimate query behind the flood instead of dropping it
        self.node.serve(
            keys.inference_info(r), InfoRequest, self.handle_info, cache_s=0.02, depth=1024
        )
        self.node.serve(keys.inference_linear_filter(r), InfoRequest, self.handle_linear_filter)
        self.node.subscribe(
            keys.stream_desired_any(r), StreamSample, self.handle_stream, dims,
            rate_hz=STREAM_RATE_LIMIT_HZ,
        )  # fmt: skip

    # helpers -----------------------------------------------------------------------------
    def _model(self, name: str) -> LoadedModel:
        try:
            return self.registry.get(name)
        except ModelUnavailable as exc:
            raise RequestRejected(str(exc), code="unknown_model") from exc

    def _check_length(self, what: str, n: int, model: LoadedModel) -> None:
        if n < model.window:
            raise RequestRejected(
                f"{what} has {n} samples; the {model.name} model needs at least T={model.window}"
            )
        if n > self.config.max_samples:
            raise RequestRejected(
                f"{what} has {n} samples; this service takes at most {self.config.max_samples} "
                "per request: split the trajectory"
            )

    def _reply(
        self,
        q: np.ndarray,
        t0: float,
        model: LoadedModel,
        history: tuple | list = (),
        stopped: str = "",
    ) -> FeedforwardResponse:
        return FeedforwardResponse(
            seq=self.node.next_seq(),
            stamp=now(),
            feedforward=np.ascontiguousarray(q, dtype=np.float64),
            error_history=[float(e) for e in history],
            seconds=time.perf_counter() - t0,
            model_fingerprint=model.fingerprint,
            stopped=stopped,
        )

    def _budget_left(self, t0: float) -> float:
        """s left of a request that arrived at `t0` (perf_counter), the reply's margin kept."""
        spent = time.perf_counter() - t0
        return max(0.1, self.config.request_budget_s - REPLY_MARGIN_S - spent)

    def _compute(self, kind: str, args: dict, t0: float, progress=None):
        """Run one request on the worker; it ends (killed) at the request's budget, counted
        from `t0` (perf_counter at arrival), with REPLY_MARGIN_S left to send the reply."""
        try:
            return self.worker.call(
                kind, args, progress, self.config.busy_wait_s, self._budget_left(t0)
            )
        except WorkerError as exc:
            raise RequestRejected(str(exc), code=exc.code) from exc

    # queryables --------------------------------------------------------------------------
    def handle_filter(self, req: FilterRequest) -> FeedforwardResponse:
        t0 = time.perf_counter()
        m = self._model(req.model)
        if not get_kind(m.name).inverse:
            raise RequestRejected(
                f"the filter runs an inverse model (BRNN, linear, ...); {m.name!r} is for ILC",
                "unknown_model",
            )
        self._check_length("desired", len(req.desired), m)
        q_f = self._compute("filter", {"model": m.name, "desired": req.desired}, t0)
        return self._reply(q_f, t0, m)

    def handle_ilc(self, req: IlcRequest) -> FeedforwardResponse:
        t0 = time.perf_counter()
        m = self._model("forward")
        self._check_length("desired", len(req.desired), m)
        self._check_ilc(req)
        progress_key = None
        if req.request_id:
            try:
                progress_key = keys.ilc_progress(self.config.robot, req.request_id)
            except ValueError as exc:
                raise RequestRejected(str(exc)) from exc

        def progress(k: int, err: float) -> None:
            if progress_key is None:
                return
            msg = IlcProgress(
                seq=self.node.next_seq(),
                stamp=now(),
                request_id=req.request_id,
                iteration=k,
                max_iterations=req.max_iterations,
                error=float(err),
            )
            # a few messages per request: never dropped (BLOCK), unlike the real-time stream
            self.node.session.put(
                progress_key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK
            )

        cfg = {
            "max_iterations": req.max_iterations,
            "tolerance": req.tolerance,
            "adjoint": self.config.ilc_adjoint,
            "floor": self.config.ilc_floor,
            "time_budget_s": self.config.ilc_time_budget_s,
            "initial_step": float(req.initial_step),
        }
        args = {"model": m.name, "desired": req.desired, "initial": req.initial, "config": cfg}
        res = self._compute("ilc", args, t0, progress)
        log.info(
            "ILC N=%d: %d iterations, %.2f s, error %.4g -> %.4g rad (%s)",
            len(req.desired), res.iterations, res.seconds,
            res.error_history[0], res.error_history[-1], res.reason,
        )  # fmt: skip
        stopped = "time_budget" if res.reason.startswith(TIME_BUDGET) else ""
        reply = self._reply(res.u, t0, m, res.error_history, stopped)
        reply.next_step = float(res.next_step)
        return reply

    def _check_ilc(self, req: IlcRequest) -> None:
        """Refuse an ILC request outside this service's bounds (iterations, work, step)."""
        cap = self.config.max_ilc_iterations
        if not 0 <= req.max_iterations <= cap:
            raise RequestRejected(f"max_iterations must be in [0, {cap}], got {req.max_iterations}")
        if not req.tolerance >= 0:
            raise RequestRejected(f"tolerance must be >= 0, got {req.tolerance}")
        if not 0 < req.initial_step <= MAX_INITIAL_STEP:
            raise RequestRejected(
                f"initial_step must be in (0, {MAX_INITIAL_STEP:g}], got {req.initial_step}"
            )
        work = len(req.desired) * req.max_iterations
        if work > self.config.max_ilc_work:
            raise RequestRejected(
                f"ILC of N={len(req.desired)} x {req.max_iterations} iterations = {work} "
                f"sample-iterations is over this service's cap of {self.config.max_ilc_work}: "
                "ask for fewer iterations or a shorter trajectory"
            )

    def handle_gradient(self, req: GradientRequest) -> FeedforwardResponse:
        t0 = time.perf_counter()
        m = self._model("forward")
        self._check_length("command", len(req.command), m)
        args = {"model": m.name, "command": req.command, "error": req.error}
        return self._reply(self._compute("gradient", args, t0), t0, m)

    MAX_FIT_MODELS = 16  # model names one fit request may list

    def handle_fit(self, req: FitRequest) -> FitReply:
        """Each asked (or every loaded) model's prediction error on one run against its test
        set; a model not loaded is in `skipped` with the reason."""
        t0 = time.perf_counter()
        names = self._fit_models(req.models)
        n, cap = len(req.command), self.config.max_fit_samples
        if n > cap:
            raise RequestRejected(
                f"a fit check takes at most {cap} samples, got {n}: send the last {cap} of the run"
            )
        work = n * (len(names) or len(self.registry.info()))
        if work > self.config.max_fit_work:
            raise RequestRejected(
                f"a fit check of {n} samples x {work // n} models is over this service's cap "
                f"of {self.config.max_fit_work} sample-models: ask for fewer models per request"
            )
        threshold = float(req.threshold) or self.config.fit_threshold  # 0: per kind
        if threshold and not 1.0 <= threshold <= 1000.0:
            raise RequestRejected(f"threshold must be in [1, 1000] (0: default), got {threshold}")
        args = {"models": names, "command": req.command, "measured": req.measured,
                "threshold": threshold}  # fmt: skip
        fits, skipped = self._compute("fit", args, t0)
        return FitReply(seq=self.node.next_seq(), stamp=now(), fits=fits, skipped=skipped,
                        seconds=time.perf_counter() - t0)  # fmt: skip

    def _fit_models(self, models: list) -> list[str]:
        if len(models) > self.MAX_FIT_MODELS:
            raise RequestRejected(f"at most {self.MAX_FIT_MODELS} models per fit check")
        known = kind_names()
        for name in models:
            if not isinstance(name, str) or name not in known:
                raise RequestRejected(
                    f"unknown model {name!r}; known models: {list(known)}", "unknown_model"
                )
        return list(dict.fromkeys(models))

    def reload_directory(self, spec: str) -> Path:
        """Where a ReloadRequest may load from: "" is the start directory, a name is a
        subdirectory of the models root, a path must resolve (symlinks too) inside the root."""
        root = (self.config.models_root or self.config.models_dir).resolve()
        if not spec:
            directory = self.config.models_dir
        elif "/" not in spec and "\\" not in spec and spec not in (".", ".."):
            try:
                directory = root / keys.check_id(spec, "model set name")
            except ValueError as exc:
                raise RequestRejected(str(exc)) from exc
        else:
            directory = Path(spec)
        resolved = directory.resolve()
        if resolved != root and not resolved.is_relative_to(root):
            raise RequestRejected(
                f"models directory {spec!r} is outside the models root {root}: give a model "
                "set name or a path inside it (the service's --models-root)"
            )
        if not resolved.is_dir():
            raise RequestRejected(f"models directory {resolved} does not exist")
        return resolved

    def handle_reload(self, req: ReloadRequest) -> ModelInfo:
        directory = self.reload_directory(req.models_dir)
        report = self.registry.scan(directory)
        lost = sorted(set(self.registry.info()) - set(report.models))
        if report.errors or lost or not report.models:
            why = "; ".join(report.errors) or (
                f"it has no {' or '.join(lost)} model and would unload the loaded one"
                if lost
                else "it holds no model"
            )
            raise RequestRejected(
                f"not reloading from {directory}: {why}; the current models stay",
                code="unknown_model",
            )
        # the child first: busy (or failing), it refuses and both keep the old weights. No
        # deadline: killing a child mid-load only makes its replacement load again (measured:
        # on the loaded host the scan alone used up the 5 s); the stream is not held meanwhile
        try:
            self.worker.reload(directory, wait_s=self.config.busy_wait_s)
        except WorkerError as exc:
            code = exc.code if exc.code in ("busy", "time_budget") else "internal"
            raise RequestRejected(f"compute worker: {exc}", code=code) from exc
        try:
            self.registry.load(directory, strict=True)
        except ValueError as exc:
            raise RequestRejected(str(exc), code="unknown_model") from exc
        settle_heap(collect=False)  # the new models out of the stream's garbage collections
        return self.handle_info(InfoRequest())

    def handle_info(self, _req: InfoRequest) -> ModelInfo:
        c = self.config
        limits = {
            "max_samples": c.max_samples, "max_ilc_iterations": c.max_ilc_iterations,
            "max_ilc_work": c.max_ilc_work, "request_budget_s": c.request_budget_s,
            "max_fit_samples": c.max_fit_samples, "max_fit_work": c.max_fit_work,
            "fit_threshold": c.fit_threshold,
        }  # fmt: skip
        models, kinds = self.registry.info(), describe_kinds()
        return ModelInfo(
            seq=self.node.next_seq(), stamp=now(), models=models, limits=limits, kinds=kinds
        )

    def handle_linear_filter(self, _req: InfoRequest) -> FeedforwardFilter:
        """The loaded linear FIR's taps, for a robot to run when the learned q_f is late."""
        m = self._model("linear")
        return FeedforwardFilter(
            seq=self.node.next_seq(), stamp=now(), model=f"linear {m.fingerprint}",
            **filter_taps(m.model),
        )  # fmt: skip

    # stream ------------------------------------------------------------------------------
    def _streamable(self, model: str) -> LoadedModel:
        """The loaded model a stream asks for; ModelUnavailable if it cannot be streamed."""
        current = self.registry.get(model)
        if not get_kind(current.name).streamable:
            raise ModelUnavailable(f"model {model!r} cannot be streamed (not a streamable kind)")
        return current

    def _session(self, name: str, model: str = "inverse") -> _Session | None:
        s = self._sessions.get(name)
        try:
            current = self._streamable(model)
        except ModelUnavailable as exc:
            if name not in self._warned_no_model:
                log.warning("stream %s: dropping samples: %s", name, exc)
                self._warned_no_model.add(name)
            return s  # an active stream keeps its model until it ends
        # A stream keeps the model it started with; a new stream picks up a reloaded one.
        if s is not None and not s.filter.active and s.model is not current:
            s.filter, s.model = self._filter(current), current
        if s is None:
            self._expire()
            if len(self._sessions) >= self.config.max_sessions:
                log.warning("stream %s refused: %d sessions open", name, len(self._sessions))
                return None
            pub = self.node.session.declare_publisher(
                keys.stream_feedforward(self.config.robot, name),
                priority=zenoh.Priority.REAL_TIME,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            s = _Session(self._filter(current), current, pub)
            self._sessions[name] = s
            log.info("stream %s opened (%s, window T=%d)", name, current.name, current.window)
        return s

    @staticmethod
    def _filter(m: LoadedModel) -> StreamingFilter:
        return StreamingFilter(m.model, fast=m.fast if m.fast is not None else False)

    def _expire(self) -> None:
        cutoff = time.monotonic() - self.config.session_timeout_s
        for name in [n for n, s in self._sessions.items() if s.last_seen < cutoff]:
            log.info("stream %s idle for %.0f s: closed", name, self.config.session_timeout_s)
            self._sessions.pop(name).publisher.undeclare()

    def handle_stream(self, msg: StreamSample, key: str) -> None:
        """One q_d(t) of session <key chunk>: publish every q_f it completes."""
        arrival = time.perf_counter()
        name = str(key).split("/")[-2]
        s = self._session(name, msg.model)
        if s is None:
            return
        s.last_seen = time.monotonic()
        if msg.reset:
            s.filter.reset()
        try:
            outputs = s.filter.push(msg.seq, msg.position, end=msg.end)
        except ValueError as exc:
            log.warning("stream %s: dropped sample %d: %s", name, msg.seq, exc)
            return
        if msg.end:
            log.info("stream %s ended at %d: %s", name, msg.seq, s.filter.stats)
        for index, q_f in outputs:
            out = FeedforwardSample(
                seq=self.node.next_seq(),
                stamp=now(),
                index=index,
                feedforward=q_f,
                latency_s=time.perf_counter() - arrival,
            )
            s.publisher.put(encode(out))

    def close(self) -> None:
        for s in self._sessions.values():
            with contextlib.suppress(Exception):  # the session may already be closed
                s.publisher.undeclare()
        self._sessions.clear()
