"""What the bridge's timing does to the arm's response: one joint excited through the bridge
(the same tick, safety filter and motion code as `robot/trajectory`), no Zenoh.

    python -m services.rr_bridge.bench --url 'rr+tcp://127.0.0.1:58654?service=Baxter' --json
    flextrack bench bridge --url 'rr+tcp://baxter-pc:58654?service=Baxter'   # MOVES THE ARM

The excitation is a sum of sines on `--joint` around the pose the arm holds (`--amplitude`
rad peak, faded in and out over 1 s). Reported: the tick's cost (the RR calls in it), the
share of ticks whose measurement was the previous sample again, the delay of the measured
joint behind the applied setpoint by cross-correlation (the arm's own lag plus the
server's and the bridge's timing: compare two servers with the same arm, e.g. the fake with
and without `--ideal-timing`, to isolate the timing), and the RMS of measured - applied.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time

import numpy as np

from services.rr_bridge.bridge import Bridge, Motion, run_loop
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.connect import connect_arm
from shared.messages import FLAG_STALE_STATE

FREQUENCIES_HZ = (0.23, 0.51, 0.97, 1.61)  # incommensurate: one clear correlation peak


def excitation(
    q0: np.ndarray, joint: int, amplitude: float, seconds: float, rate_hz: float
) -> np.ndarray:
    """N x J rows: q0 with a faded sum of sines (peak <= amplitude, rad) on `joint`."""
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    wave = sum(np.sin(2 * np.pi * f * t + k) for k, f in enumerate(FREQUENCIES_HZ))
    fade = np.clip(np.minimum(t, t[-1] - t), 0.0, 1.0)  # 1 s ramps: no step at either end
    wave = wave * (1 - np.cos(np.pi * fade)) / 2
    rows = np.repeat(np.asarray(q0, float)[None, :], len(t), axis=0)
    rows[:, joint] += amplitude * wave / np.max(np.abs(wave))
    return rows


def delay_by_xcorr(u: np.ndarray, y: np.ndarray, dt: float, max_lag_s: float = 0.3) -> float:
    """Delay of y behind u, s: the peak of their cross-correlation over lags 0..max_lag_s,
    refined between samples by a parabola through the peak and its neighbours."""
    u, y = u - u.mean(), y - y.mean()
    lags = np.arange(int(max_lag_s / dt) + 1)
    c = np.array([np.dot(u[: len(u) - k], y[k:]) for k in lags])
    k = int(np.argmax(c))
    if 0 < k < len(c) - 1:
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        return float((k + (0.5 * (c[k - 1] - c[k + 1]) / den if den else 0.0)) * dt)
    return float(k * dt)


def measure(
    url: str, limb: str = "left", interface: str = "auto", joint: int = 0,
    amplitude: float = 0.05, seconds: float = 20.0, position_speed: float | None = 1.0,
) -> dict:  # fmt: skip
    config = BridgeConfig(url=url, limb=limb, position_mode_speed=position_speed)
    with connect_arm(url, interface, limb, position_speed) as arm:
        bridge = Bridge(arm, arm.identity.desc, config)
        costs: list[float] = []
        starts: list[float] = []
        tick = bridge.tick

        def timed(t: float):
            start = time.perf_counter()
            state = tick(t)
            starts.append(start)
            costs.append(time.perf_counter() - start)
            return state

        bridge.tick = timed  # type: ignore[method-assign]
        stop = threading.Event()
        loop = threading.Thread(
            target=run_loop, args=(bridge, lambda _s: None, stop.is_set, config.rate_hz)
        )
        loop.start()
        try:
            rows = excitation(bridge.filter.applied.copy(), joint, amplitude, seconds, 100.0)
            m = bridge.run(Motion(rows=rows), timeout=3 * seconds + 10)
        finally:
            stop.set()
            loop.join(5)
        server = arm.identity.server
    u, y = np.array(m.applied)[:, joint], np.array(m.position)[:, joint]
    stale = float(np.mean([bool(f & FLAG_STALE_STATE) for f in m.flags]))
    ms = np.array(costs) * 1e3
    period_ms = np.diff(starts) * 1e3
    return {
        "url": url, "server": server, "limb": limb, "joint": joint,
        "amplitude_rad": amplitude, "seconds": seconds, "ticks": len(rows),
        "tick_ms_p50": float(np.percentile(ms, 50)), "tick_ms_p99": float(np.percentile(ms, 99)),
        "tick_period_ms_p99": float(np.percentile(period_ms, 99)),
        "late_ticks": int(np.sum(period_ms > 15.0)),  # > 1.5 periods after the previous one
        "stale_fraction": stale,
        "delay_ms": 1e3 * delay_by_xcorr(u, y, 0.01),
        "rms_error_rad": float(np.sqrt(np.mean((y - u) ** 2))),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.rr_bridge.bench", description=__doc__)
    parser.add_argument("--url", required=True, help="the arm's Robot Raconteur URL")
    parser.add_argument("--limb", default="left", choices=["left", "right"])
    parser.add_argument("--interface", default="auto", choices=["auto", "baxter", "robot"])
    parser.add_argument("--joint", type=int, default=0, help="joint index excited (0..6)")
    parser.add_argument("--amplitude", type=float, default=0.05, help="peak, rad")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    logging.getLogger("flextrack.rr_bridge").setLevel(logging.ERROR)  # late ticks: counted
    if not 0 <= args.joint < 7 or not 0 < args.amplitude <= 0.2 or args.seconds < 4:
        parser.error("need 0 <= --joint < 7, 0 < --amplitude <= 0.2 rad, --seconds >= 4")
    res = measure(args.url, args.limb, args.interface, args.joint, args.amplitude, args.seconds)
    print(json.dumps(res, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
