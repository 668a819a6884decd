"""Whole-trajectory work (BRNN filter, RNN + ILC, model gradient) in a child process.

Measured on main (issue 11): with an ILC request running on a thread of the service process,
stream round trips reached p99 218 ms (samples queued for 150 ms before the stream thread got
the GIL back), against p99 7 ms without it. The child has its own interpreter, so the stream
thread never waits for it; it also drops any real-time scheduling the service was given, so a
seconds-long ILC competes for the CPU like any batch job.

    worker = ComputeWorker(models_dir, arm.fingerprint(), arm.dof, threads=1)
    q_f = worker.call("filter", {"model": "inverse", "desired": q_d})
    u, history = worker.call("ilc", {...}, progress=lambda k, err: ...)
    worker.reload(models_dir); worker.close()

Requests are served one at a time (one child, one lock); a request that finds the child busy
for longer than its `wait_s` is refused with code "busy" (saying what runs and for how long)
instead of queueing behind a long ILC. A request still running at its `deadline_s` is ended
by killing the child (code "time_budget"): the hard bound behind the service's 5 s per request,
for work that cannot stop itself (a filter or gradient pass; ILC stops on its own budget
first). The child loads the same checkpoint directory as the service (and reloads it with it),
so both answer with the same weights; a child that dies or is killed is restarted, in the
background after a kill (requests meanwhile are told "busy").
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import threading
import time
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from shared.errors import FlextrackError
from shared.realtime import drop_realtime_priority, normal_priority

log = logging.getLogger("flextrack.inference.worker")


class WorkerError(FlextrackError, RuntimeError):
    """The child refused (`code` "bad_request"/"unknown_model") or failed ("internal")."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def compute(
    registry: Any, kind: str, a: dict[str, Any], progress: Callable[[int, float], None] | None
) -> Any:
    """One request against `registry` (a ModelRegistry); the child's and LocalCompute's body.
    Raises WorkerError for refusals."""
    from services.inference.feedforward import brnn_filter
    from services.inference.ilc import IlcConfig, model_gradient, run_ilc
    from services.inference.registry import ModelUnavailable

    try:
        if kind == "reload":
            registry.load(Path(a["models_dir"]), strict=True)
            return None
        if kind == "fit":
            return _fit(registry, a)
        model = registry.get(a["model"]).model
        if kind == "filter":
            return brnn_filter(model, a["desired"])
        if kind == "gradient":
            return model_gradient(model, a["command"], a["error"])
        if kind == "ilc":
            cfg = IlcConfig(**a["config"])
            return run_ilc(model, a["desired"], u0=a["initial"], config=cfg, progress=progress)
        raise WorkerError("internal", f"unknown request kind {kind!r}")
    except ModelUnavailable as exc:
        raise WorkerError("unknown_model", str(exc)) from exc
    except ValueError as exc:
        raise WorkerError("bad_request", str(exc)) from exc


def _fit(registry: Any, a: dict[str, Any]) -> tuple[dict, dict]:
    """The fit check (fit_check.py) of the models `a["models"]` names ([]: every loaded one);
    one that is not loaded is skipped with the reason."""
    from services.inference.fit_check import check_models
    from services.inference.registry import ModelUnavailable

    loaded, skipped = {}, {}
    for name in a["models"] or sorted(registry.info()):
        try:
            loaded[name] = registry.get(name)
        except ModelUnavailable as exc:
            skipped[name] = str(exc)
    fits, why = check_models(loaded, a["command"], a["measured"], a["threshold"])
    return fits, skipped | why


def _child(conn: Connection, models_dir: str, fingerprint: str, joints: int, threads: int) -> None:
    """The child's loop: (kind, args) in; ("progress", k, err)* then ("ok", result) or
    ("error", code, message) out."""
    drop_realtime_priority()  # batch work: never the parent's FIFO
    import torch

    from services.inference.registry import ModelRegistry

    torch.set_num_threads(max(1, threads))
    registry = ModelRegistry(fingerprint, joints)
    registry.load(Path(models_dir))
    conn.send(("ready",))

    def progress(k: int, err: float) -> None:
        conn.send(("progress", k, float(err)))

    while True:
        try:
            kind, args = conn.recv()
        except (EOFError, OSError):
            return  # the service closed the pipe: exit
        if kind == "stop":
            return
        try:
            conn.send(("ok", compute(registry, kind, args, progress)))
        except WorkerError as exc:
            conn.send(("error", exc.code, str(exc)))
        except Exception as exc:  # a bug must not take the worker down
            conn.send(("error", "internal", f"{type(exc).__name__}: {exc}"))


class _Slot:
    """One request at a time; a caller that cannot get it within `wait_s` is told busy."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.running = ""  # what holds the slot, for the busy message
        self.since = 0.0

    @contextlib.contextmanager
    def hold(self, kind: str, wait_s: float | None) -> Iterator[None]:
        if not self.lock.acquire(timeout=-1 if wait_s is None else wait_s):
            raise WorkerError(
                "busy",
                f"busy: computing {self.running} for {time.monotonic() - self.since:.1f} s "
                "(one request at a time); retry when it is done",
            )
        self.running, self.since = kind, time.monotonic()
        try:
            yield
        finally:
            self.running = ""
            self.lock.release()


class LocalCompute:
    """The same requests on the caller's thread (unit tests; no child process)."""

    def __init__(self, registry: Any):
        self.registry = registry
        self._slot = _Slot()

    def call(
        self,
        kind: str,
        args: dict[str, Any],
        progress: Callable[[int, float], None] | None = None,
        wait_s: float | None = None,
        deadline_s: float | None = None,  # not enforced in process (nothing to kill)
    ) -> Any:
        with self._slot.hold(kind, wait_s):
            return compute(self.registry, kind, args, progress)

    def reload(
        self, models_dir: Path, wait_s: float | None = None, deadline_s: float | None = None
    ) -> None:
        pass  # shares the service's registry, which the service reloads itself

    def close(self) -> None:
        pass


class ComputeWorker:
    """The service side: send a request, relay progress, return the result."""

    def __init__(
        self,
        models_dir: Path,
        fingerprint: str,
        joints: int,
        threads: int = 1,
        start_timeout_s: float = 180.0,  # importing torch on a loaded 2-core host is slow
    ):
        self._start_timeout_s = start_timeout_s
        self._args = (str(models_dir), fingerprint, joints, threads)
        self._lock = threading.Lock()
        self._slot = _Slot()
        self._restarting = threading.Event()  # a killed child is being replaced
        self._ctx = multiprocessing.get_context("spawn")  # no fork of a threaded process
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None
        with self._lock:
            self._start()

    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(
            target=_child, args=(child, *self._args), name="inference-worker", daemon=True
        )
        with normal_priority():  # the interpreter's start-up and imports: not at FIFO either
            self._proc.start()
        child.close()
        self._conn = parent
        # wait until the child has loaded its models: the service announces only after that
        if not parent.poll(self._start_timeout_s) or parent.recv()[0] != "ready":
            raise WorkerError("internal", "compute worker did not start")

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def call(
        self,
        kind: str,
        args: dict[str, Any],
        progress: Callable[[int, float], None] | None = None,
        wait_s: float | None = None,
        deadline_s: float | None = None,
    ) -> Any:
        """Run one request in the child (blocking; the GIL is free meanwhile). WorkerError
        "busy" if another request still holds the child after `wait_s` (None: wait),
        "time_budget" if it is not done `deadline_s` after it started (the child is killed)."""
        with self._slot.hold(kind, wait_s):
            if self._restarting.is_set():  # never wait for the restart's torch import
                raise WorkerError("busy", "busy: the compute worker is restarting; retry")
            reply = self._run(kind, args, progress, deadline_s)
        if reply is None:
            raise WorkerError(
                "time_budget",
                f"{kind} stopped at its time budget of {deadline_s:g} s (the compute worker "
                "restarts): send a shorter trajectory or fewer iterations",
            )
        if reply[0] == "error":
            raise WorkerError(reply[1], reply[2])
        return reply[1]

    def _run(
        self,
        kind: str,
        args: dict[str, Any],
        progress: Callable[[int, float], None] | None,
        deadline_s: float | None,
    ) -> tuple | None:
        """Send one request to the child (slot held); its reply, None if killed at the deadline."""
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                log.warning("compute worker not running: starting a new one")
                self._start()
            assert self._conn is not None
            end = None if deadline_s is None else time.monotonic() + deadline_s
            try:
                self._conn.send((kind, args))
                reply = self._receive(progress, end)
            except (EOFError, OSError, BrokenPipeError) as exc:
                self._proc = None  # restarted on the next request
                raise WorkerError("internal", f"compute worker died: {exc}") from exc
            if reply is None:
                self._kill()
                self._restart_in_background()
            return reply

    def _receive(self, progress: Callable[[int, float], None] | None, end: float | None):
        """The child's final reply, relaying progress; None if `end` (monotonic) passed."""
        assert self._conn is not None
        while True:
            left = None if end is None else end - time.monotonic()
            if left is not None and (left <= 0 or not self._conn.poll(left)):
                return None
            reply = self._conn.recv()
            if reply[0] != "progress":
                return reply
            if progress is not None:
                progress(reply[1], reply[2])

    def _kill(self) -> None:
        """End the child now (lock held): its request is over its budget."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(timeout=5.0)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def _restart_in_background(self) -> None:
        """A new child, started on a thread of its own: requests meanwhile are told "busy" at
        once instead of waiting for the torch import."""

        def restart() -> None:
            try:
                with self._lock:
                    if self._proc is None:
                        self._start()
            except Exception:
                log.exception("compute worker restart failed (the next request retries)")
            finally:
                self._restarting.clear()

        self._restarting.set()  # before the slot is free: nobody starts a child meanwhile
        threading.Thread(target=restart, name="inference-worker-restart", daemon=True).start()

    def reload(
        self, models_dir: Path, wait_s: float | None = None, deadline_s: float | None = None
    ) -> None:
        self.call("reload", {"models_dir": str(models_dir)}, wait_s=wait_s, deadline_s=deadline_s)
        self._args = (str(models_dir), *self._args[1:])  # a restarted child loads these

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                with contextlib.suppress(OSError):
                    self._conn.send(("stop", {}))
                self._conn.close()
                self._conn = None
            if self._proc is not None:
                self._proc.join(timeout=5.0)
                if self._proc.is_alive():
                    self._proc.terminate()
                    self._proc.join(timeout=2.0)
                self._proc = None
