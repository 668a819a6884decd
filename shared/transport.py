"""Zenoh configuration and the small service toolkit every flextrack process uses.

Topology by default: one router on loopback (`tcp/127.0.0.1:7447`, an embedded Python
session in router mode, see `Router`), every service a client of it, multicast scouting
off. Override per process with flags or environment (read once at the CLI edge, see
`ZenohSettings.from_env`), or hand over a full zenoh JSON5 file for multi-host setups
(`zenohd` routers on several hosts, TLS, access control).

    settings = ZenohSettings.from_env()              # FLEXTRACK_ZENOH_* variables
    with Node(settings, robot="baxter", service="robot_emulator", instance="0") as node:
        node.serve(keys.robot_info("baxter"), InfoRequest, lambda req: info)
        node.wait_for_shutdown()                     # SIGINT / SIGTERM

Callbacks never run user code, and Zenoh's receive path never waits for us: each queryable
and subscriber hands its input to a drop-oldest ring drained by threads of its own (per-key
queues and rate limits for subscriptions, see shared.inbox), so neither a slow handler nor a
flood on one key stalls the session. Endpoints only accept their exact key: a wildcard query or
put that merely intersects it is refused.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from shared import keys
from shared.codec import DecodeError, check_size, decode, encode, max_bytes
from shared.errors import FlextrackError
from shared.inbox import Inbox, LatestByKey
from shared.messages import ErrorReply, now
from shared.realtime import drop_realtime_priority, settle_heap, watch_gc_pauses

log = logging.getLogger("flextrack.transport")
M = TypeVar("M")
R = TypeVar("R")

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
# Input bounds of every Node. Streams are 100 Hz: 10x that per key is more than any client
# needs and bounds what a flood on one key costs; 256 samples is 2.5 s of a 100 Hz stream.
STREAM_RATE_LIMIT_HZ = 1000.0
STREAM_QUEUE_DEPTH = 256
RING_DEPTH = 4096  # Zenoh-side ring per subscription, in front of the per-key queues
QUERY_QUEUE_DEPTH = 64  # queries waiting per queryable; the oldest are dropped beyond
MAX_ERROR_CHARS = 2000  # of an ErrorReply's message (the rest is cut and counted)


def is_concrete(key: str) -> bool:
    """A key without wildcards (`*`, `**`, `$*`): it names exactly one resource."""
    return "*" not in key and "$" not in key


def key_accepted(pattern: str, key: str) -> bool:
    """Does a sample on `key` belong to a subscription on `pattern`? Only if `key` is
    `pattern` itself, or a concrete key that `pattern` includes: a wildcard put that merely
    intersects the subscription (robot/*, robot/comm$*, flextrack/**) is not accepted."""
    if key == pattern:
        return is_concrete(key)
    if not is_concrete(key) or is_concrete(pattern):
        return False
    try:
        return zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key))
    except Exception:  # not a valid key expression
        return False


@dataclass(frozen=True)
class ZenohSettings:
    """How this process joins the Zenoh network."""

    mode: str = "client"  # services are clients of one router; "peer" for a mesh
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()  # clients listen nowhere; routers on their endpoint
    config_file: str | None = None  # a full zenoh JSON5 config; the fields above then only
    # override what is set explicitly via env/flags
    extra: Mapping[str, Any] = field(default_factory=dict)  # json5 path -> value overrides
    wait: float = 5.0  # s a service waits for its router at start; containers start in any
    # order (compose's depends_on conditions are not honoured everywhere), so compose sets more

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> ZenohSettings:
        """FLEXTRACK_ZENOH_CONNECT (comma list), _LISTEN, _MODE, _CONFIG; then overrides."""
        env = os.environ if environ is None else environ
        kwargs: dict[str, Any] = {}
        if env.get("FLEXTRACK_ZENOH_CONNECT"):
            kwargs["connect"] = tuple(
                e.strip() for e in env["FLEXTRACK_ZENOH_CONNECT"].split(",") if e.strip()
            )
        if env.get("FLEXTRACK_ZENOH_LISTEN"):
            kwargs["listen"] = tuple(
                e.strip() for e in env["FLEXTRACK_ZENOH_LISTEN"].split(",") if e.strip()
            )
        if env.get("FLEXTRACK_ZENOH_MODE"):
            kwargs["mode"] = env["FLEXTRACK_ZENOH_MODE"]
        if env.get("FLEXTRACK_ZENOH_CONFIG"):
            kwargs["config_file"] = env["FLEXTRACK_ZENOH_CONFIG"]
        if env.get("FLEXTRACK_ZENOH_WAIT"):
            try:
                kwargs["wait"] = float(env["FLEXTRACK_ZENOH_WAIT"])
            except ValueError:
                wait = env["FLEXTRACK_ZENOH_WAIT"]
                raise ValueError(f"FLEXTRACK_ZENOH_WAIT={wait!r} is not seconds") from None
        kwargs.update({k: v for k, v in overrides.items() if v is not None})
        for k in ("connect", "listen"):
            if isinstance(kwargs.get(k), str):
                kwargs[k] = tuple(e for e in kwargs[k].split(",") if e)
        return cls(**kwargs)

    @property
    def router_endpoint(self) -> str:
        return self.connect[0] if self.connect else DEFAULT_ENDPOINT

    def as_env(self) -> dict[str, str]:
        """Environment that makes a child process join the same network."""
        env = {"FLEXTRACK_ZENOH_CONNECT": ",".join(self.connect), "FLEXTRACK_ZENOH_MODE": self.mode}
        if self.config_file:
            env["FLEXTRACK_ZENOH_CONFIG"] = self.config_file
        return env


# The real-time priority's transmit queue. Zenoh's default (2 batches, drop after waiting
# 1 ms) lost setpoints on a busy 2-core host whenever the sender thread was descheduled; 4
# batches and 5 ms (half a tick) kept them, until a host freeze: this VM stops for 45-130 ms
# in about half the minutes (services/coordinator/runs/host_stalls.py), the loops then make
# up their ticks in a burst (teleop: up to 25 q_d at once), and a 4-batch queue, each express
# sample a batch of its own, dropped 3 q_d (bench realtime, 2026-12-15). 16 is Zenoh's
# maximum; batches are allocated only when used.
REALTIME_TRANSPORT = {
    "transport/link/tx/queue/size/real_time": 16,
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop": 5000,  # us
}
# The largest message any flextrack process takes from the network (Zenoh's default: 1 GiB).
# The largest legal one is an ILC request at its cap, 2 x 20,000 x 7 doubles (2.2 MB), or a
# trajectory reply, 3 x 10,000 x 7 (1.7 MB); a larger one is dropped by Zenoh while it is being
# reassembled, at the router as at every service, so a 100 MB put costs no process 100 MB. Every
# message that reaches a service is then held against its key's own cap before it is copied
# (shared.codec.max_bytes). Measured (bench hostile, 2026-12-19): with 16 MiB, 6 MB payloads
# through the router left it 53 MB larger and the services 24-39 MB; the growth follows this cap.
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
TRANSPORT_DEFAULTS = {**REALTIME_TRANSPORT, "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES}


def build_config(settings: ZenohSettings) -> zenoh.Config:
    if settings.config_file:
        try:
            config = zenoh.Config.from_file(settings.config_file)
        except Exception as exc:
            raise RuntimeError(f"cannot load zenoh config {settings.config_file}: {exc}") from exc
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
    defaults = zenoh.Config()
    for path, value in TRANSPORT_DEFAULTS.items():  # unless a config file chose otherwise
        if config.get_json(path) == defaults.get_json(path):
            config.insert_json5(path, json.dumps(value))
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    for path, value in settings.extra.items():
        config.insert_json5(path, json.dumps(value))
    return config


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if not proto or not host or not port.isdigit():
        raise ValueError(f"endpoint {endpoint!r} is not like tcp/127.0.0.1:7447")
    return host.strip("[]"), int(port)


def endpoint_reachable(endpoint: str, timeout: float = 0.3) -> bool:
    """True if something accepts TCP connections at a tcp/host:port endpoint."""
    try:
        host, port = endpoint_host_port(endpoint)
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_session(settings: ZenohSettings, retries: float = 5.0) -> zenoh.Session:
    """Open a session; clients retry for `retries` s so services can start before the router."""
    deadline = time.monotonic() + retries
    waiting = False
    while True:
        try:
            return zenoh.open(build_config(settings))
        except Exception as exc:  # zenoh raises ZError; message says what failed
            if not waiting and retries >= 10.0:
                log.info("waiting up to %.0f s for a zenoh router at %s", retries, settings.connect)
                waiting = True
            if time.monotonic() >= deadline:
                raise RuntimeError(
                    f"cannot join zenoh network via {list(settings.connect)} "
                    f"as {settings.mode}: {exc}. "
                    "Is a router running? (`flextrack up` starts one)"
                ) from exc
            time.sleep(0.2)


class Router:
    """An embedded Zenoh router (a Python session in router mode): no separate install."""

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        config_file: str | None = None,
        connect: tuple[str, ...] = (),
    ):
        """`connect`: other routers to link to (two sites); retried until they answer."""
        self.endpoint = endpoint
        settings = ZenohSettings(
            mode="router", connect=connect, listen=(endpoint,), config_file=config_file
        )
        self.session = zenoh.open(build_config(settings))

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cached(handler: Callable[[Any], Any], max_age_s: float) -> Callable[[Any], bytes]:
    """handler's encoded reply, recomputed at most every `max_age_s` (the request is ignored:
    only for endpoints whose answer does not depend on it, like info)."""
    last: list[Any] = [-1.0, b""]

    def answer(request: Any) -> bytes:
        t = time.monotonic()
        if t - last[0] > max_age_s:
            last[1] = encode(handler(request))
            last[0] = t
        return last[1]

    return answer


class RemoteError(FlextrackError, RuntimeError):
    """A service refused a request; `code` is ErrorReply.code."""

    def __init__(self, key: str, code: str, message: str):
        super().__init__(f"{key}: {code}: {message}")
        self.key, self.code, self.message = key, code, message


class NoReply(FlextrackError, TimeoutError):
    pass


class RequestRejected(FlextrackError, ValueError):
    """Raise from a handler to reply_err with code 'bad_request' and this message."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


class Node:
    """One Zenoh session with a liveliness token, worker-thread handlers and clean shutdown."""

    def __init__(
        self, settings: ZenohSettings, robot: str, service: str, instance: str | None = None
    ):
        self.robot = keys.check_id(robot)
        self.service = service
        self.instance = instance or uuid.uuid4().hex[:8]
        self.session = open_session(settings, retries=settings.wait)
        watch_gc_pauses()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._entities: list[Any] = []
        self._watchers: list[ServiceWatcher] = []
        self._seq = itertools.count(1)  # next() is atomic: safe from every worker thread
        self._inboxes: dict[str, Inbox] = {}
        self._dropped: dict[str, int] = {}  # samples dropped before decoding, by reason
        self.token = None

    # lifecycle ---------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare the liveliness token: call once every endpoint is declared. Startup is
        over then, so the heap is settled first (shared.realtime.settle_heap: no
        startup-sized garbage collection later, on a 100 Hz path)."""
        settle_heap()
        self.token = self.session.liveliness().declare_token(
            keys.alive(self.robot, self.service, self.instance)
        )

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM set the stop flag; the main thread then closes the session."""

        def handler(signum: int, _frame: Any) -> None:
            log.info("signal %s: shutting down %s", signum, self.service)
            self._stop.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def wait_for_shutdown(self, poll: float = 0.2) -> None:
        while not self._stop.wait(poll):
            pass

    def close(self) -> None:
        self._stop.set()
        if self.token is not None:
            self.token.undeclare()
            self.token = None
        for watcher in self._watchers:
            with contextlib.suppress(Exception):
                watcher.close()
        self._watchers.clear()
        for entity in reversed(self._entities):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self._entities.clear()
        for inbox in self._inboxes.values():
            inbox.close()
        for t in self._threads:
            t.join(timeout=2.0)
        self.session.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def next_seq(self) -> int:
        return next(self._seq)

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # endpoints ---------------------------------------------------------------------------
    def watch(
        self, service: str, on_change: Callable[[ServiceInstance, bool], None] | None = None
    ) -> ServiceWatcher:
        """Liveliness of `service` instances on this node's robot (closed with the node)."""
        watcher = ServiceWatcher(self.session, service, self.robot, on_change)
        self._watchers.append(watcher)
        return watcher

    def publisher(self, key: str, realtime: bool = True) -> zenoh.Publisher:
        """Command/state streams: real-time priority, express, drop rather than queue."""
        if realtime:
            pub = self.session.declare_publisher(
                key, priority=zenoh.Priority.REAL_TIME, express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )  # fmt: skip
        else:
            pub = self.session.declare_publisher(key)
        self._entities.append(pub)
        return pub

    def serve(
        self,
        key: str,
        request_cls: type[M],
        handler: Callable[[M], Any],
        dims: Mapping[str, int] | None = None,
        realtime: bool = False,
        depth: int = QUERY_QUEUE_DEPTH,
        cache_s: float = 0.0,
    ) -> None:
        """Queryable on `key`: decode -> handler -> encode reply. Any failure becomes an
        ErrorReply (reply_err) and a log line; the worker keeps serving.

        Only queries on exactly `key` are answered: a wildcard query that merely intersects
        it (`robot/*`, `robot/st$*`, `flextrack/**`) is refused with code "wrong_key". Queries
        wait in a drop-oldest ring of `depth` (a flood never blocks Zenoh's receive path; a
        dropped query ends at its sender with no reply). `cache_s` > 0 (read-only endpoints
        such as info) reuses an encoded reply that young, so a flood of queries on the
        endpoint costs a reply each, not a handler call each."""
        queryable = self.session.declare_queryable(key, zenoh.handlers.RingChannel(depth))
        self._entities.append(queryable)
        # Replies inherit the query's priority (zenoh 1.10 ignores a reply priority); express
        # still skips batching.
        reply_opts: dict[str, Any] = {"express": True} if realtime else {}
        if cache_s > 0:
            handler = _cached(handler, cache_s)

        def worker() -> None:
            if not realtime:  # batch work never inherits the process's SCHED_FIFO
                drop_realtime_priority()
            for query in queryable:
                with query:
                    asked = str(query.key_expr)
                    if asked != key:
                        self._reply_error(
                            query, key, "wrong_key",
                            f"query on {asked!r}: this endpoint answers only {key!r}",
                        )  # fmt: skip
                        continue
                    self._answer(query, key, request_cls, handler, dims, reply_opts)

        self._spawn(worker, f"serve:{key}")

    def _answer(
        self,
        query: zenoh.Query,
        key: str,
        request_cls: type,
        handler: Callable,
        dims: Mapping[str, int] | None,
        reply_opts: dict[str, Any],
    ) -> None:
        try:
            if query.payload is not None:  # over the type's cap: refused before it is copied
                check_size(len(query.payload), request_cls, dict(dims or {}))
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = decode(payload, request_cls, dict(dims or {}))
            reply = handler(request)
            query.reply(query.key_expr, reply if isinstance(reply, bytes) else encode(reply),
                        **reply_opts)  # fmt: skip
        except DecodeError as exc:
            self._reply_error(query, key, "decode_error", str(exc))
        except RequestRejected as exc:
            self._reply_error(query, key, exc.code, str(exc))
        except Exception as exc:  # a bug must not take the service down
            log.exception("handler for %s failed", key)
            self._reply_error(query, key, "internal", f"{type(exc).__name__}: {exc}")

    def _reply_error(self, query: zenoh.Query, key: str, code: str, message: str) -> None:
        if len(message) > MAX_ERROR_CHARS:  # one line, and always within ErrorReply's cap
            message = message[:MAX_ERROR_CHARS] + f"... ({len(message)} characters)"
        log.warning("%s: refused request: %s: %s", key, code, message)
        try:
            query.reply_err(
                encode(ErrorReply(seq=self.next_seq(), stamp=now(), code=code, message=message))
            )
        except Exception:
            log.exception("could not send error reply on %s", key)

    def subscribe(
        self,
        key: str,
        msg_cls: type[M],
        handler: Callable[[M, str], None],
        dims: Mapping[str, int] | None = None,
        latest_only: bool = False,
        rate_hz: float | None = STREAM_RATE_LIMIT_HZ,
        depth: int = STREAM_QUEUE_DEPTH,
    ) -> Inbox:
        """Subscriber drained by worker threads; bad samples are logged and skipped.

        Samples on a key expression other than `key` itself (or, for a pattern such as
        `stream/*/desired`, other than one concrete key it includes) are dropped: a put on
        `robot/*` never reaches the `robot/command` handler. Each concrete key has its own
        drop-oldest queue of `depth` samples, served round-robin at most `rate_hz` samples/s
        per key (see shared.inbox), so a flood on one key costs only that key.
        `latest_only` keeps a queue of one: a slow consumer sees the newest sample, never a
        backlog (right for state streams).
        """
        # The ring is Zenoh's side: it never blocks the receive path (a full FifoChannel
        # did, stalling every endpoint of the session). The drain only sorts by key.
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(RING_DEPTH))
        self._entities.append(sub)
        inbox = Inbox(depth=1 if latest_only else depth, rate_hz=rate_hz)
        self._inboxes[key] = inbox
        cap = max_bytes(msg_cls, dict(dims or {}))

        def drain() -> None:
            for sample in sub:
                sample_key = str(sample.key_expr)
                if not key_accepted(key, sample_key):
                    self._drop(key, "not this subscription's key", sample_key)
                elif len(sample.payload) > cap:  # refused before it is copied or decoded
                    self._drop(key, f"over the {cap}-byte cap of {msg_cls.__name__}", sample_key)
                else:
                    inbox.offer(sample_key, sample.payload.to_bytes())
            inbox.close()

        def worker() -> None:
            while (item := inbox.take()) is not None:
                sample_key, payload = item
                try:
                    msg = decode(payload, msg_cls, dict(dims or {}))
                except DecodeError as exc:
                    log.warning("%s: dropped bad sample: %s", sample_key, exc)
                    continue
                try:
                    handler(msg, sample_key)
                except Exception:
                    log.exception("subscriber handler for %s failed", key)

        self._spawn(drain, f"drain:{key}")
        self._spawn(worker, f"sub:{key}")
        return inbox

    def _drop(self, key: str, reason: str, sample_key: str) -> None:
        """Count a sample dropped before decoding; log the 1st, 10th, 100th... of each reason."""
        n = self._dropped[reason] = self._dropped.get(reason, 0) + 1
        if n in (1, 10, 100, 1000, 10000, 100000):
            log.warning("%s: dropped sample on %r (%d so far): %s", key, sample_key, n, reason)

    def request(
        self,
        key: str,
        msg: Any,
        reply_cls: type[R],
        timeout: float = 10.0,
        dims: Mapping[str, int] | None = None,
    ) -> R:
        return request(self.session, key, msg, reply_cls, timeout, dims)


def request(
    session: zenoh.Session,
    key: str,
    msg: Any,
    reply_cls: type[R],
    timeout: float = 10.0,
    dims: Mapping[str, int] | None = None,
    realtime: bool = False,
) -> R:
    """One query, one decoded reply. Raises RemoteError (refused) or NoReply (nobody answered)."""
    opts: dict[str, Any] = {}
    if realtime:
        opts = {"priority": zenoh.Priority.REAL_TIME, "express": True}
    t0 = time.monotonic()
    replies = session.get(key, payload=encode(msg), timeout=timeout, **opts)
    for reply in replies:
        if reply.ok is not None:
            check_size(len(reply.ok.payload), reply_cls, dict(dims or {}))
            return decode(reply.ok.payload.to_bytes(), reply_cls, dict(dims or {}))
        raw = reply.err.payload.to_bytes()
        try:
            err = decode(raw, ErrorReply)
        except DecodeError:
            raise RemoteError(key, "error", raw.decode(errors="replace")) from None
        raise RemoteError(key, err.code, err.message)
    waited = time.monotonic() - t0
    if waited < 0.9 * timeout:  # the query ended early: nobody (any more) serves the key
        raise NoReply(
            f"no reply from {key}: the query ended after {waited:.1f} s of the {timeout:g} s "
            "allowed (the service is not running, or it went away mid-request)"
        )
    raise NoReply(f"no reply from {key} within {timeout} s (is the service running?)")


@dataclass(frozen=True)
class ServiceInstance:
    robot: str
    service: str
    instance: str


def discover(
    session: zenoh.Session, service: str = "*", robot: str = "*", timeout: float = 1.0
) -> list[ServiceInstance]:
    """Services currently announced by liveliness tokens."""
    found = []
    for reply in session.liveliness().get(keys.alive_any(service, robot), timeout=timeout):
        if reply.ok is not None:
            try:
                found.append(ServiceInstance(*keys.parse_alive(str(reply.ok.key_expr))))
            except ValueError:
                continue
    return sorted(set(found), key=lambda s: (s.robot, s.service, s.instance))


class ServiceWatcher:
    """The live set of announced services, kept by a liveliness subscriber with history:
    a late joiner first receives every token already declared, then each arrival (PUT) and
    departure (DELETE). Zenoh's callback only records the newest state per token key
    (shared.inbox.LatestByKey, never blocking: a full FIFO channel behind a slow `on_change`
    stalled the whole session's receive path); our own thread applies it."""

    def __init__(
        self,
        session: zenoh.Session,
        service: str = "*",
        robot: str = "*",
        on_change: Callable[[ServiceInstance, bool], None] | None = None,
    ):
        self._on_change = on_change  # (instance, present), called on the watcher's thread
        self._present: set[ServiceInstance] = set()
        self._changed = threading.Condition()
        self._pending = LatestByKey()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_any(service, robot), self._offer, history=True
        )
        self._thread = threading.Thread(target=self._drain, name="liveliness", daemon=True)
        self._thread.start()

    def _offer(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: record the token's state, nothing else."""
        self._pending.offer(str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE)

    def _drain(self) -> None:
        drop_realtime_priority()  # bookkeeping: never competes with a SCHED_FIFO tick
        while (item := self._pending.take()) is not None:
            key, present = item
            try:
                inst = ServiceInstance(*keys.parse_alive(key))
            except ValueError:
                continue
            with self._changed:
                if present:
                    self._present.add(inst)
                else:
                    self._present.discard(inst)
                self._changed.notify_all()
            if self._on_change is not None:
                try:
                    self._on_change(inst, present)
                except Exception:
                    log.exception("liveliness callback failed for %s", inst)

    def present(self) -> list[ServiceInstance]:
        with self._changed:
            return sorted(self._present, key=lambda s: (s.robot, s.service, s.instance))

    def wait(self, count: int, timeout: float) -> list[ServiceInstance]:
        """Block until at least `count` instances are announced (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while len(self._present) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"only {len(self._present)} of {count} announced")
                self._changed.wait(min(left, 0.5))
        return self.present()

    def close(self) -> None:
        self._sub.undeclare()
        self._pending.close()
        self._thread.join(timeout=2.0)


def new_client_id(name: str) -> str:
    """A readable, unique commander id: who (name), which process (pid), and a nonce."""
    return keys.check_id(f"{name}-{os.getpid()}-{uuid.uuid4().hex[:4]}", "client id")


def declare_commander(session: zenoh.Session, robot: str, client: str) -> Any:
    """The liveliness token that ties a client's command lease to its session: undeclare
    it (or close the session, or die) and the robot frees the lease at once."""
    return session.liveliness().declare_token(keys.alive(robot, "commander", client))


def wait_for_service(
    session: zenoh.Session, service: str, robot: str = "*", timeout: float = 20.0, count: int = 1
) -> list[ServiceInstance]:
    """Block until at least `count` instances of `service` are announced."""
    watcher = ServiceWatcher(session, service, robot)
    try:
        return watcher.wait(count, timeout)
    except TimeoutError:
        raise TimeoutError(
            f"{service} on robot {robot!r} did not announce itself within {timeout} s"
        ) from None
    finally:
        watcher.close()


def add_zenoh_arguments(parser: Any) -> None:
    """The flags every service's __main__ accepts (argparse), mirrored by FLEXTRACK_ZENOH_*."""
    parser.add_argument(
        "--connect", help=f"comma-separated zenoh endpoints (default: env or {DEFAULT_ENDPOINT})"
    )
    parser.add_argument("--mode", choices=["client", "peer"], help="zenoh session mode")
    parser.add_argument("--zenoh-config", help="a zenoh JSON5 config file (multi-host, TLS, ACL)")
    parser.add_argument("--log-level", default=os.environ.get("FLEXTRACK_LOG_LEVEL", "INFO"))


def settings_from_args(args: Any) -> ZenohSettings:
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return ZenohSettings.from_env(
        connect=args.connect, mode=args.mode, config_file=args.zenoh_config
    )
