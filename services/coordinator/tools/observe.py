"""Observability: record flextrack streams to MCAP (Foxglove), echo a key, measure its rate.

    flextrack record --out run.mcap              # every flextrack/** sample until Ctrl-C
    flextrack echo flextrack/baxter/robot/state --count 5
    flextrack hz flextrack/baxter/robot/state

Samples are decoded with shared.codec after peeking their type; MCAP channels are
JSON-encoded with a JSON schema per message type (arrays as nested number lists), one
channel per (key, type), so Foxglove plots e.g. `/flextrack/baxter/robot/state.position[3]`.
Zenoh callbacks only enqueue the raw bytes; decoding and writing happen in another thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import queue
import signal
import subprocess
import sys
import threading
import time
import types
import typing
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from mcap.writer import Writer

from shared import messages
from shared.codec import DecodeError, decode, peek_type
from shared.realtime import background_priority

log = logging.getLogger("flextrack.record")
MESSAGE_TYPES: dict[str, type] = {
    cls.SCHEMA_NAME: cls
    for cls in vars(messages).values()
    if isinstance(cls, type) and hasattr(cls, "SCHEMA_NAME")
}
_JSON_TYPES = {float: "number", int: "integer", bool: "boolean", str: "string"}


def to_jsonable(value: Any) -> Any:
    """Message field values as JSON: arrays become (nested) lists, numpy scalars numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


def _hint_schema(hint: Any) -> dict[str, Any]:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [_hint_schema(a) for a in args if a is not type(None)]
        schema = options[0] if len(options) == 1 else {"anyOf": options}
        return {"anyOf": [schema, {"type": "null"}]} if type(None) in args else schema
    if origin in (list, tuple):
        return {"type": "array", "items": _hint_schema(args[0]) if args else {}}
    if hint is dict or origin is dict:
        return {"type": "object"}
    return {"type": _JSON_TYPES.get(hint, "string")}


def json_schema(cls: type) -> dict[str, Any]:
    """JSON schema of a message dataclass (arrays: nested number arrays, one level per dim)."""
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("array")
        if spec is None:
            props[f.name] = _hint_schema(hints[f.name])
            continue
        item: dict[str, Any] = {"type": "integer" if "i" in spec.dtype else "number"}
        for _ in spec.shape:
            item = {"type": "array", "items": item}
        props[f.name] = {"anyOf": [item, {"type": "null"}]} if f.metadata["optional"] else item
    return {"title": cls.SCHEMA_NAME, "type": "object", "properties": props}


def decode_any(data: bytes) -> Any:
    """Decode a flextrack message of any registered type (DecodeError if it is none)."""
    name, _version = peek_type(data)
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise DecodeError(f"unknown message type {name!r}")
    return decode(data, cls)


@dataclass
class _Sample:
    key: str
    data: bytes
    t_ns: int  # arrival wall clock, ns since the epoch


class SampleQueue:
    """A subscriber whose callback only enqueues (bounded: drops, and counts, on overflow)."""

    def __init__(self, session: zenoh.Session, key: str, maxsize: int = 100_000):
        self.queue: queue.Queue[_Sample] = queue.Queue(maxsize)
        self.dropped = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.queue.put_nowait(
                _Sample(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            )
        except queue.Full:
            self.dropped += 1

    def get(self, timeout: float) -> _Sample | None:
        try:
            return self.queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._sub.undeclare()


class McapRecorder:
    """Write every sample on `key` to an MCAP file until `close()` (then it is complete)."""

    def __init__(self, session: zenoh.Session, out: Path, key: str = "flextrack/**"):
        self.out = Path(out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.out, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="flextrack")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.counts: Counter[tuple[str, str]] = Counter()
        self.undecodable = 0
        self.unwritable = 0  # decoded samples MCAP refused (e.g. a stamp beyond its 64 bits)
        self._stop = threading.Event()
        self._samples = SampleQueue(session, key)
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._thread.start()

    def _channel(self, key: str, name: str) -> int:
        if name not in self._schemas:
            schema = json.dumps(json_schema(MESSAGE_TYPES[name])).encode()
            self._schemas[name] = self._writer.register_schema(name, "jsonschema", schema)
        if (key, name) not in self._channels:
            self._channels[(key, name)] = self._writer.register_channel(
                "/" + key, "json", self._schemas[name]
            )
        return self._channels[(key, name)]

    def _write(self, s: _Sample) -> None:
        try:
            msg = decode_any(s.data)
        except DecodeError:
            self.undecodable += 1
            return
        name = msg.SCHEMA_NAME
        stamp = getattr(msg, "stamp", 0.0)
        self._writer.add_message(
            self._channel(s.key, name),
            log_time=s.t_ns,
            data=json.dumps(to_jsonable(msg)).encode(),
            publish_time=int(stamp * 1e9) if stamp else s.t_ns,
            sequence=int(getattr(msg, "seq", 0)) & 0xFFFFFFFF,
        )
        self.counts[(s.key, name)] += 1

    def _drain(self) -> None:
        while not self._stop.is_set() or not self._samples.queue.empty():
            sample = self._samples.get(timeout=0.1)
            if sample is None:
                continue
            try:
                self._write(sample)
            except Exception as exc:  # one sample MCAP cannot hold must not end the recording
                self.unwritable += 1
                if self.unwritable in (1, 10, 100, 1000):
                    log.warning("record: sample on %s not written (%d so far): %s: %s",
                                sample.key, self.unwritable, type(exc).__name__, exc)  # fmt: skip

    def close(self) -> None:
        """Stop subscribing, write what is queued, finish the file (index, summary)."""
        self._samples.close()
        self._stop.set()
        self._thread.join()
        self._writer.finish()
        self._file.close()

    @property
    def dropped(self) -> int:
        return self._samples.dropped


def cli_argv(settings, *command: str) -> list[str]:
    """`flextrack <command>` as a child process's argv, on the caller's Zenoh network."""
    argv = [sys.executable, "-m", "services.coordinator", "--connect", ",".join(settings.connect)]
    if settings.config_file:
        argv += ["--zenoh-config", str(settings.config_file)]
    return [*argv, *command]


@contextlib.contextmanager
def watching(settings, out: Path, logs: Path, key: str = "flextrack/**") -> Iterator[None]:
    """What a user adds to a live run (issue 27): the `--record` recorder (recording_process,
    to `out`) and one extra subscriber on `key`, `flextrack echo` decoding and printing every
    sample, a tool of the user's at normal priority. Both stop after the block."""
    with recording_process(settings, out, logs / "record.log"):
        with open(logs / "echo.log", "wb") as sink:
            proc = subprocess.Popen(
                cli_argv(settings, "echo", key), stdout=subprocess.DEVNULL, stderr=sink,
                stdin=subprocess.DEVNULL,
            )  # fmt: skip
        try:
            time.sleep(1.0)  # its session up and subscribed before the run starts
            if proc.poll() is not None:
                why = (logs / "echo.log").read_text()[-500:]
                raise RuntimeError(f"flextrack echo {key} exited: {why}")
            yield
        finally:
            _stop_child(proc, 5.0)


@contextlib.contextmanager
def recording_process(settings, out: Path, log: Path, timeout_s: float = 30.0) -> Iterator[None]:
    """`flextrack record --out FILE` as a child process around the block: its own session,
    queue and interpreter (a recorder in the caller's process competes for its GIL with the
    100 Hz relay), at nice 19 once it is recording (on a saturated host it yields the CPU to
    the 100 Hz paths and writes the file from its queue; its start-up is not starved).
    Starts recording before the block (it waits for the child's line), and stops it with
    SIGTERM after, so the file is complete."""
    argv = cli_argv(settings, "record", "--out", str(Path(out).resolve()))
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as sink:
        proc = subprocess.Popen(
            argv, stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + timeout_s
        while b"recording" not in log.read_bytes():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the recorder did not start: {log.read_text()[-500:]}")
            time.sleep(0.05)
        background_priority(proc.pid)
        yield
    finally:
        _stop_child(proc, timeout_s)


def _stop_child(proc: subprocess.Popen, timeout_s: float) -> None:
    """SIGTERM (it flushes what it holds), then SIGKILL if it has not exited in `timeout_s`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def recording(session: zenoh.Session, out: Path | None) -> Iterator[McapRecorder | None]:
    """`with recording(session, path):` around an experiment; a no-op when `out` is None."""
    if out is None:
        yield None
        return
    recorder = McapRecorder(session, out)
    try:
        yield recorder
    finally:
        recorder.close()


def rate_stats(arrivals_s: np.ndarray) -> dict[str, float]:
    """`ros2 topic hz`-style numbers from arrival times (s): rate, and gap min/max/std."""
    if len(arrivals_s) < 2:
        return {"rate_hz": 0.0, "samples": float(len(arrivals_s))}
    gaps = np.diff(np.sort(arrivals_s))
    span = float(arrivals_s.max() - arrivals_s.min())
    return {
        "rate_hz": (len(arrivals_s) - 1) / span if span > 0 else float("inf"),
        "samples": float(len(arrivals_s)),
        "gap_min_ms": float(gaps.min() * 1e3),
        "gap_max_ms": float(gaps.max() * 1e3),
        "gap_std_ms": float(gaps.std() * 1e3),
    }


def summarize(value: Any, digits: int = 4) -> Any:
    """Rounded, compact form of a decoded message for printing."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, list):
        return [summarize(v, digits) for v in value]
    if isinstance(value, dict):
        return {k: summarize(v, digits) for k, v in value.items()}
    return value
