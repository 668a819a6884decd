"""Client of the inference service: BRNN filter, RNN + ILC, model gradient, reload.

client = InferenceClient(session, "baxter")
q_f = client.filter(q_d)                        # BRNN, whole trajectory
q_f, history = client.ilc(q_d, progress=cb)     # RNN + ILC, progress per iteration
"""

from __future__ import annotations

import itertools
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from shared import keys
from shared.codec import DecodeError, decode
from shared.messages import (
    FeedforwardFilter,
    FeedforwardResponse,
    FilterRequest,
    FitReply,
    FitRequest,
    GradientRequest,
    IlcProgress,
    IlcRequest,
    InfoRequest,
    ModelInfo,
    ReloadRequest,
    now,
)
from shared.transport import RemoteError, request


@dataclass
class InferenceClient:
    session: zenoh.Session
    robot: str
    timeout: float = 600.0  # s: ILC on a 2500-step trajectory takes seconds, not minutes

    def __post_init__(self) -> None:
        self._seq = itertools.count(1)  # next() is atomic: safe from several threads

    def _next_seq(self) -> int:
        return next(self._seq)

    def info(self) -> ModelInfo:
        msg = InfoRequest(seq=self._next_seq(), stamp=now())
        return request(self.session, keys.inference_info(self.robot), msg, ModelInfo, 10.0)

    def reload(self, models_dir: str = "") -> ModelInfo:
        msg = ReloadRequest(seq=self._next_seq(), stamp=now(), models_dir=models_dir)
        return request(self.session, keys.inference_reload(self.robot), msg, ModelInfo, 60.0)

    def linear_filter(self) -> FeedforwardFilter:
        """The loaded linear FIR as a robot-side filter (RemoteError: no linear model)."""
        msg = InfoRequest(seq=self._next_seq(), stamp=now())
        key = keys.inference_linear_filter(self.robot)
        return request(self.session, key, msg, FeedforwardFilter, 10.0)

    def filter(self, desired: np.ndarray, model: str = "inverse") -> FeedforwardResponse:
        """q_f of a whole trajectory through an inverse model ("inverse" BRNN, "linear")."""
        msg = FilterRequest(
            seq=self._next_seq(), stamp=now(), desired=np.asarray(desired, float), model=model
        )
        return request(
            self.session, keys.inference_filter(self.robot), msg, FeedforwardResponse, self.timeout
        )

    FIT_SAMPLES = 3000  # the service's default max_fit_samples: a longer run sends its tail

    def fit(
        self,
        command: np.ndarray,
        measured: np.ndarray,
        models: tuple[str, ...] = (),
        threshold: float = 0.0,
        timeout: float = 30.0,
    ) -> FitReply:
        """Do the loaded models (or `models`) still fit this run (q_c, q: N x J rad)? The
        last FIT_SAMPLES rows of a longer run are what is checked."""
        msg = FitRequest(
            seq=self._next_seq(), stamp=now(),
            command=np.ascontiguousarray(np.asarray(command, float)[-self.FIT_SAMPLES :]),
            measured=np.ascontiguousarray(np.asarray(measured, float)[-self.FIT_SAMPLES :]),
            models=list(models), threshold=float(threshold),
        )  # fmt: skip
        return request(self.session, keys.inference_fit(self.robot), msg, FitReply, timeout)

    def gradient(self, command: np.ndarray, error: np.ndarray) -> np.ndarray:
        msg = GradientRequest(
            seq=self._next_seq(),
            stamp=now(),
            command=np.asarray(command, float),
            error=np.asarray(error, float),
        )
        reply = request(
            self.session,
            keys.inference_gradient(self.robot),
            msg,
            FeedforwardResponse,
            self.timeout,
        )
        return reply.feedforward

    def ilc(
        self,
        desired: np.ndarray,
        initial: np.ndarray | None = None,
        max_iterations: int = 50,
        tolerance: float = 1e-4,
        progress: Callable[[IlcProgress], None] | None = None,
    ) -> FeedforwardResponse:
        """RNN + ILC on the service; `progress` sees each iteration as it is published.

        The service answers every request within its time budget (5 s): an ILC that needs
        longer comes back `stopped="time_budget"` with its best u and the line search's next
        step, and this call goes on from there with the iterations left, so the result is that
        of one uninterrupted run. A chunk the service had to kill is sent again (at most
        `CHUNK_RETRIES` times), after waiting out `busy` while its worker restarts.
        """
        request_id = uuid.uuid4().hex[:12]
        done = [0]  # iterations finished by earlier chunks: progress counts across chunks
        sub, worker = self._follow_progress(request_id, done, max_iterations, progress)
        try:
            u = None if initial is None else np.asarray(initial, float)
            step, history, seconds, reply = 1.0, [], 0.0, None
            while reply is None or (reply.stopped == "time_budget" and done[0] < max_iterations):
                reply = self._ilc_chunk(
                    desired, u, max_iterations - done[0], tolerance, step, request_id
                )
                iterations = len(reply.error_history) - 1
                history += reply.error_history[1:] if history else reply.error_history
                seconds += reply.seconds
                done[0] += iterations
                u, step = reply.feedforward, reply.next_step
                if reply.stopped == "time_budget" and iterations == 0:
                    # Not one iteration fits the service's budget: q_d back as "RNN + ILC"
                    # would be a silently wrong result, so say so instead.
                    raise RemoteError(
                        keys.inference_ilc(self.robot), "time_budget",
                        f"not one ILC iteration fits the service's time budget "
                        f"({reply.seconds:.1f} s spent on the first pass alone): the host is "
                        "too loaded or the trajectory too long; retry on a quieter host or "
                        "split the trajectory",
                    )  # fmt: skip
            reply.error_history, reply.seconds = history, seconds
            if done[0] >= max_iterations:
                reply.stopped = ""  # every iteration asked for ran: not cut short
            return reply
        finally:
            if sub is not None:
                sub.undeclare()
            if worker is not None:
                worker.join(timeout=2.0)

    CHUNK_RETRIES = 3  # chunks the service killed (time_budget) that are sent again
    BUSY_WAIT_S = 120.0  # how long a chunk waits for a busy (e.g. restarting) compute worker

    def _ilc_chunk(
        self, desired, initial, max_iterations: int, tolerance: float, step: float, request_id: str
    ) -> FeedforwardResponse:
        killed, waited = 0, 0.0
        while True:
            msg = IlcRequest(
                seq=self._next_seq(),
                stamp=now(),
                desired=np.asarray(desired, float),
                initial=initial,
                max_iterations=max_iterations,
                tolerance=tolerance,
                request_id=request_id,
                initial_step=step,
            )
            try:
                return request(
                    self.session, keys.inference_ilc(self.robot), msg, FeedforwardResponse,
                    self.timeout,
                )  # fmt: skip
            except RemoteError as exc:
                killed += exc.code == "time_budget"
                if exc.code not in ("busy", "time_budget") or killed > self.CHUNK_RETRIES:
                    raise
                if exc.code == "busy" and waited >= self.BUSY_WAIT_S:
                    raise
                time.sleep(0.5)  # a killed worker restarts in the background (seconds)
                waited += 0.5

    def _follow_progress(self, request_id: str, done: list[int], total: int, progress):
        """A subscriber + drain thread that hands each IlcProgress to `progress`, its
        iteration counted from the first chunk; (None, None) without a callback."""
        if progress is None:
            return None, None
        sub = self.session.declare_subscriber(
            keys.ilc_progress(self.robot, request_id), zenoh.handlers.RingChannel(256)
        )

        def drain() -> None:  # our thread, not Zenoh's: the callback may redraw a bar
            for sample in sub:
                try:
                    p = decode(sample.payload.to_bytes(), IlcProgress)
                except DecodeError:
                    continue
                if p.iteration == 0 and done[0] > 0:
                    continue  # a continuation's start is the previous chunk's end
                progress(replace(p, iteration=p.iteration + done[0], max_iterations=total))

        worker = threading.Thread(target=drain, name="ilc-progress", daemon=True)
        worker.start()
        return sub, worker
