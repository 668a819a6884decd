"""The jitter-buffer slack D, chosen for this host at the start of a run.

The robot plays index n L + D ticks after q_d(n) reached it (L the BRNN's lookahead), and
q_f(n) comes back one inference round trip after q_d(n + L) was sent, so q_f(n) is in time
when that round trip is shorter than D ticks. A fixed D tuned on one host is too short on
a slower one (every stall a fallback) and too long on a fast one (reference delay for
nothing). `probe_round_trips` streams a few seconds of a smooth reference through the
inference service the run will use (its own stream session, the same keys and priority)
and `choose_slack` takes D from a high quantile of the measured round trips, within
[MIN_SLACK, MAX_SLACK]: beyond that, the robot's linear filter stands in for a late q_f
(shared/feedforward_mode.py) instead of every tick paying a longer delay.

    slack, report = measured_slack(env, lookahead)   # report: round trip p50/p99/p99.9
    slack = choose_slack(round_trips_s)              # pure: the rule alone
"""

from __future__ import annotations

import math
import time
import uuid

import numpy as np

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop_relay import InferenceStream
from shared.messages import FeedforwardSample, StreamSample, now
from shared.periodic import run_periodic
from shared.robot_description import load_arm

RATE_HZ = 100.0
MIN_SLACK = 3  # ticks: below this one ordinary scheduling hiccup is a fallback
MAX_SLACK = 10  # ticks (100 ms more reference delay): longer stalls are the linear filter's
QUANTILE = 0.999  # of the round trips the slack must cover
# on top: the relay to the robot, the robot's tick phase, and the tail a 3 s probe does not
# see (measured 2026-12-19, load 8: the probe's p99.9 said 2 ticks, the run needed 4 for 0.4 %)
MARGIN_TICKS = 2
PROBE_S = 3.0  # seconds of probe stream at start


def choose_slack(round_trips_s: np.ndarray, period_s: float = 1.0 / RATE_HZ) -> int:
    """D (ticks) covering the QUANTILE of the round trips (s) plus MARGIN_TICKS, clipped to
    [MIN_SLACK, MAX_SLACK]; MAX_SLACK when nothing came back."""
    rt = np.asarray(round_trips_s, float)
    rt = rt[np.isfinite(rt)]
    if not len(rt):
        return MAX_SLACK
    need = math.ceil(float(np.quantile(rt, QUANTILE)) / period_s - 1e-9) + MARGIN_TICKS
    return int(min(max(need, MIN_SLACK), MAX_SLACK))


def probe_round_trips(env: Live, lookahead: int, seconds: float = PROBE_S) -> np.ndarray:
    """Stream `seconds` of a smooth q_d at 100 Hz through the inference service; per q_f(n)
    the time from sending q_d(n + lookahead) to q_f(n) arriving, s (NaN: never came)."""
    session, robot = env.node.session, env.robot.robot
    name = "slack" + uuid.uuid4().hex[:8]
    arm = load_arm()
    n_samples = int(seconds * RATE_HZ)
    t = np.arange(n_samples)[:, None] / RATE_HZ
    q_d = arm.home + 0.05 * np.sin(2 * np.pi * 0.3 * t + np.arange(arm.dof))
    sent = np.full(n_samples, np.nan)
    back = np.full(n_samples, np.nan)

    def arrived(ff: FeedforwardSample) -> None:
        if 0 <= ff.index < n_samples:
            back[ff.index] = time.monotonic()

    stream = InferenceStream(session, robot, name, arm.dof, arrived, depth=4096)

    def work(k: int, _now: float) -> bool:
        sent[k] = time.monotonic()
        stream.put(StreamSample(seq=k, stamp=now(), position=q_d[k], reset=k == 0))
        return k + 1 >= n_samples

    try:
        run_periodic(work, 1.0 / RATE_HZ, lambda: False)
        stream.put(StreamSample(seq=n_samples, stamp=now(), position=q_d[-1], end=True))
        time.sleep(0.3)  # the tail's q_f
    finally:
        stream.close()
    # q_f(n) needs q_d(n + lookahead); the stream's tail (after the last q_d) is not timed
    n = n_samples - lookahead
    return back[:n] - sent[lookahead : lookahead + n]


def measured_slack(env: Live, lookahead: int, seconds: float = PROBE_S) -> tuple[int, dict]:
    """(D, report) from a probe stream on this host now; the report goes in the run's JSON."""
    rt = probe_round_trips(env, lookahead, seconds)
    got = rt[np.isfinite(rt)] * 1e3
    slack = choose_slack(rt)
    report: dict = {
        "ticks": slack, "chosen": "measured", "probe_s": seconds, "bound": [MIN_SLACK, MAX_SLACK],
        "quantile": QUANTILE, "samples": len(rt), "answered": len(got),
    }  # fmt: skip
    if len(got):
        report |= {f"round_trip_{k}_ms": float(np.percentile(got, p))
                   for k, p in (("p50", 50), ("p99", 99), ("p999", 99.9))}  # fmt: skip
        report["round_trip_max_ms"] = float(got.max())
    return slack, report


def resolve_slack(env: Live, lookahead: int, slack: int | None, log=print) -> tuple[int, dict]:
    """The run's D: `slack` when given (--slack), else measured now; logged either way."""
    if slack is not None:
        return slack, {"ticks": slack, "chosen": "given"}
    slack, report = measured_slack(env, lookahead)
    log(
        f"jitter slack D = {slack} ticks, measured: inference round trip p50 "
        f"{report.get('round_trip_p50_ms', float('nan')):.1f} ms, p99.9 "
        f"{report.get('round_trip_p999_ms', float('nan')):.1f} ms over {PROBE_S:g} s "
        f"(bound {MIN_SLACK}-{MAX_SLACK}; --slack overrides)"
    )
    return slack, report
