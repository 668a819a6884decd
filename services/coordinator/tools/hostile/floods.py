"""Floods of one key at a time, sent by a process of its own, while this one asks `info`.

The flooder runs in a child process: in the asking process it would hold that process's GIL
between its 5000 sends a second, and `info_stall_s` would measure the asker's own wait for
its interpreter rather than the service (a client of the service is a process of its own).
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from services.coordinator.tools.hostile.common import (
    ATTACK_SEQ,
    ROBOT,
    CampaignConfig,
    attack,
    session,
)
from services.coordinator.tools.hostile.report import Counts
from shared import keys
from shared.codec import encode
from shared.messages import InfoRequest, ModelInfo, RobotInfo, StreamSample, Twist
from shared.transport import NoReply, RemoteError, request

FLOODS = ("robot/command", "robot/step", "inference/stream", "teleop/twist", "inference/info")
UNANSWERED_S = 3.0  # an info probe's timeout; an unanswered probe counts as this long


def _target(name: str, arm) -> tuple[str, str, Callable[[int], bytes]]:
    """(key, "put" or "get", message i) of flood `name`."""
    far = arm.upper + 1.0
    floods = {
        "robot/command": (keys.robot_command(ROBOT), "put",
                          lambda i: encode(attack(ATTACK_SEQ + 2 * i, 0.0, far))),
        "robot/step": (keys.robot_step(ROBOT), "get", lambda i: encode(attack(i, 0.0, far))),
        "inference/stream": (keys.stream_desired(ROBOT, "flood"), "put",
                             lambda i: encode(StreamSample(seq=i, stamp=0.0, position=arm.home))),
        "teleop/twist": (keys.teleop_twist(ROBOT), "put",
                         lambda i: encode(Twist(seq=i, stamp=0.0, twist=np.full(6, 0.1)))),
        "inference/info": (keys.inference_info(ROBOT), "get",
                           lambda i: encode(InfoRequest(seq=i, stamp=0.0))),
    }  # fmt: skip
    return floods[name]


def flood(endpoint: str, name: str, seconds: float, hz: float, started: Callable = print) -> int:
    """Send flood `name` at `hz` for `seconds` (at most twice that on a slow host); the count."""
    from shared.robot_description import load_arm

    key, how, make = _target(name, load_arm())
    s = session(endpoint)
    try:
        pub = s.declare_publisher(key) if how == "put" else None
        total, sent = int(seconds * hz), 0
        started()
        t0 = time.monotonic()
        for i in range(total):
            if pub is not None:
                pub.put(make(i))
            else:  # a query that nobody waits for: its handler is dropped at once
                s.get(key, handler=lambda _r: None, payload=make(i), timeout=1.0)
            sent += 1
            ahead = t0 + (i + 1) / hz - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            if time.monotonic() - t0 > seconds * 2:
                break
        return sent
    finally:
        s.close()


def _flood_child(conn, endpoint: str, name: str, seconds: float, hz: float) -> None:
    conn.send(("done", flood(endpoint, name, seconds, hz, lambda: conn.send(("started",)))))


def probe_info(session: zenoh.Session, stop: threading.Event, period: float) -> list[float]:
    """Latency of info on the emulator and inference, every `period` s, until `stop`."""
    worst: list[float] = []
    asks = [(keys.robot_info(ROBOT), RobotInfo), (keys.inference_info(ROBOT), ModelInfo)]
    while not stop.is_set():
        for key, cls in asks:
            t0 = time.monotonic()
            try:
                msg = InfoRequest(seq=1, stamp=time.time())
                request(session, key, msg, cls, timeout=UNANSWERED_S)
                worst.append(time.monotonic() - t0)
            except (NoReply, RemoteError):
                worst.append(UNANSWERED_S)  # unanswered (or dropped): the whole timeout
        stop.wait(period)
    return worst


def _one_flood(s: zenoh.Session, endpoint: str, name: str, cfg: CampaignConfig) -> dict:
    """Flood `name` from a child process; info probed from here while it runs."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_flood_child, args=(child, endpoint, name, cfg.flood_s,
                                                  cfg.flood_hz), daemon=True)  # fmt: skip
    proc.start()
    stop, worst = threading.Event(), []
    prober = threading.Thread(target=lambda: worst.extend(probe_info(s, stop, cfg.probe_period_s)))
    sent, t0 = 0, time.monotonic()
    try:
        if parent.poll(120) and parent.recv()[0] == "started":
            t0 = time.monotonic()
            prober.start()
            if parent.poll(cfg.flood_s * 2 + 30):
                sent = parent.recv()[1]
            time.sleep(0.3)  # the backlog, if any, shows in the probes
    finally:
        stop.set()
        if prober.is_alive():
            prober.join()
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    return {"sent": sent, "seconds": round(time.monotonic() - t0, 2) if sent else 0.0,
            "info_max_s": round(max(worst, default=UNANSWERED_S), 4), "info_probes": len(worst),
            "info_p50_s": round(float(np.median(worst)), 4) if worst else None,
            "info_unanswered": sum(1 for w in worst if w >= UNANSWERED_S)}  # fmt: skip


def phase_floods(s: zenoh.Session, endpoint: str, cfg: CampaignConfig, counts: Counts, log) -> None:
    stalls = {}
    for name in FLOODS:
        stalls[name] = r = _one_flood(s, endpoint, name, cfg)
        counts.messages += r["sent"]
        log(f"flood {name}: {r['sent']} in {r['seconds']} s, info max "
            f"{r['info_max_s'] * 1e3:.0f} ms over {r['info_probes']} probes")  # fmt: skip
    counts.info_stall_s = max(s["info_max_s"] for s in stalls.values())
    counts.details["floods"] = stalls
