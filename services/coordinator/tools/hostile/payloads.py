"""Oversized and deeply nested payloads on every input key, and the memory after them.

Each payload is sent as a query to every queryable (its refusal is timed: `max_decode_s`
is the slowest refusal by the codec, `decode_error` within a round trip) and put on every
subscribed key. A payload over Zenoh's message limit (shared.transport.MAX_MESSAGE_BYTES)
never reaches a service: the router drops it while reassembling it, so its query ends
unanswered; those are counted apart (`transport_dropped`). `memory_growth_mb` is the largest
growth of a service's resident memory (router included) from before the phase to after it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import zenoh

from services.coordinator.tools.hostile.common import ROBOT, Processes
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.codec import MAX_DEPTH
from shared.transport import MAX_MESSAGE_BYTES

QUERY_TIMEOUT_S = 2.0  # a refusal takes a round trip; a dropped payload ends unanswered
SETTLE_S = 1.0  # before memory is read again: the services' queues drain


def _payloads() -> dict[str, Callable[[], bytes]]:
    """name -> a builder (built one at a time: the 100 MB one is not kept around)."""
    head = msgpack.packb({"type": "IlcRequest", "v": 1, "x": None})[:-1]
    near = int(0.9 * MAX_MESSAGE_BYTES)
    return {
        "map_25mb_2m_entries": lambda: msgpack.packb({str(i): i for i in range(2_000_000)}),
        "bin_100mb": lambda: b"\xc6" + (100_000_000).to_bytes(4, "big") + bytes(100_000_000),
        # just under Zenoh's limit: these reach the services, which refuse them by their size
        # or (the many small objects under an ILC request's cap) by their object count
        "map_under_transport_limit": lambda: msgpack.packb({str(i): i for i in range(near // 11)}),
        "objects_under_transport_limit": lambda: msgpack.packb(
            {"type": "IlcRequest", "v": 1, "x": [[0] * 10] * (near // 11)}
        ),
        "nested_100k_deep": lambda: head + b"\x91" * 100_000 + b"\xc0",
        "nested_just_too_deep": lambda: head + b"\x91" * MAX_DEPTH + b"\xc0",
    }


QUERIES = (keys.robot_trajectory, keys.robot_step, keys.robot_reset, keys.robot_info,
           keys.inference_filter, keys.inference_ilc, keys.inference_info, keys.teleop_reset,
           keys.teleop_info)  # fmt: skip
PUTS = (keys.robot_command, keys.robot_feedforward, keys.robot_stop, keys.teleop_twist,
        lambda r: keys.stream_desired(r, "hostile"))  # fmt: skip


def rss_mb(pid: int) -> float:
    """Resident memory of process `pid` (Linux /proc), MB; 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def memory(procs: Processes) -> dict[str, float]:
    return {name: rss_mb(p.pid) for name, (p, _) in procs.procs.items() if p.poll() is None}


def _query(s: zenoh.Session, key: str, payload: bytes) -> tuple[float, str]:
    """(seconds, outcome) of one query: the error code, "accepted" or "no reply"."""
    t0 = time.monotonic()
    for reply in s.get(key, payload=payload, timeout=QUERY_TIMEOUT_S):
        if reply.ok is not None:
            return time.monotonic() - t0, "accepted"
        raw = reply.err.payload.to_bytes()
        try:  # a service's ErrorReply; anything else is Zenoh's own ("Timeout"): unanswered
            code = str(msgpack.unpackb(raw)["code"])
        except Exception:
            code = "no reply"
        return time.monotonic() - t0, code
    return time.monotonic() - t0, "no reply"


def _attack(s: zenoh.Session, name: str, payload: bytes, counts: Counts, out: dict) -> None:
    """One payload on every queryable (timed) and every subscribed key."""
    over_transport = len(payload) > MAX_MESSAGE_BYTES
    for key_of in QUERIES:
        key = key_of(ROBOT)
        seconds, code = _query(s, key, payload)
        counts.messages += 1
        out.setdefault(name, {})[key] = {"seconds": round(seconds, 4), "code": code}
        if code == "accepted":
            counts.unauthorized_accepted += 1
        elif code == "no reply" and over_transport:
            counts.details["transport_dropped"] = counts.details.get("transport_dropped", 0) + 1
        else:  # refused by the service (or, if "no reply", lost: as slow as the timeout)
            counts.max_decode_s = max(counts.max_decode_s, seconds)
    for key_of in PUTS:
        s.put(key_of(ROBOT), payload)
        counts.messages += 1


def phase_payloads(s: zenoh.Session, procs: Processes, counts: Counts, log) -> None:
    """Every payload on every input key; the refusal times and the memory after."""
    before = memory(procs)
    refusals: dict = {}
    for name, build in _payloads().items():
        payload = build()
        _attack(s, name, payload, counts, refusals)
        del payload
    time.sleep(SETTLE_S)
    after = memory(procs)
    growth = {n: round(after[n] - before[n], 1) for n in before if n in after}
    counts.memory_growth_mb = max(growth.values(), default=0.0)
    counts.details["payloads"] = {"refusals": refusals, "rss_before_mb": before,
                                  "memory_growth_mb": growth}  # fmt: skip
    slowest = max(((n, k, r["seconds"]) for n, by in refusals.items() for k, r in by.items()
                   if r["code"] != "no reply"), key=lambda t: t[2], default=None)  # fmt: skip
    dropped = counts.details.get("transport_dropped", 0)
    log(f"payloads: max_decode_s {counts.max_decode_s:.4f} (slowest {slowest}), memory growth "
        f"{growth} MB, {dropped} dropped by the transport")  # fmt: skip
