"""bench realtime's analysis (services/coordinator/tools/bench_realtime.analyse), on a
synthetic run with known timing: no services."""

from __future__ import annotations

import numpy as np

from services.coordinator.runs.teleop import RealtimeRun
from services.coordinator.science.realtime import RealtimeRecord
from services.coordinator.tools.bench_realtime import analyse

TICK = 0.01


def _run(ticks: int, tail: int, feedforward_late: set[int]) -> tuple[RealtimeRun, list[float]]:
    """Twists for `ticks` ticks; the teleop publishes q_d n 2 ms after twist n, and `tail`
    more q_d after the script ended; the robot applies n 270 ms after q_d n arrived."""
    twists = [100.0 + k * TICK for k in range(ticks)]
    n_all = range(ticks + tail)
    stamp = {n: 100.0 + n * TICK + 0.002 for n in n_all}
    desired_at = {n: stamp[n] + 0.001 for n in n_all}
    applied = {n: desired_at[n] + 0.27 for n in n_all}
    ff_at = {n: desired_at[n + 24] + 0.003 for n in n_all if n + 24 in desired_at}
    sent = {n: ff_at[n] + 0.0005 for n in ff_at if n not in feedforward_late}
    record = RealtimeRecord(fallback=[n in feedforward_late for n in n_all])
    timing = {"desired_at": desired_at, "desired_stamp": stamp, "feedforward_at": ff_at,
              "sent_at": sent, "applied_stamp": applied}  # fmt: skip
    run = RealtimeRun(record, np.zeros((0, 7)), np.array([]), mode="robot", delay_ticks=27,
                      timing=timing, lost={"desired": 0})  # fmt: skip
    return run, twists


def test_hops_and_fallbacks_of_a_known_run():
    run, twists = _run(ticks=500, tail=50, feedforward_late={100, 101})
    out = analyse(run, twists, lookahead=24, slack=3)
    assert out["fallback_ticks"] == 2 and out["lost_samples"] == 0
    hops = out["hops"]
    np.testing.assert_allclose(hops["twist_to_desired"]["max_ms"], 2.0, atol=1e-3)
    np.testing.assert_allclose(hops["inference_round_trip"]["p50_ms"], 3.0, atol=1e-3)
    # the tail after the script ended has no twist behind it: not an end-to-end latency
    assert hops["end_to_end"]["n"] == 500
    np.testing.assert_allclose(hops["end_to_end"]["max_ms"], 273.0, atol=1e-3)
    # margin = applied - sent = 270 - 240 - 3.5 ms: D = 0 costs every tick, D >= 1 only the
    # two never sent and the last 24 (no q_f in this synthetic run: nothing flushed them)
    assert out["fallback_share_by_slack"]["0"] == 1.0
    np.testing.assert_allclose(out["fallback_share_by_slack"]["1"], 26 / 550)
    assert out["fallback_share_by_slack"]["10"] == out["fallback_share_by_slack"]["1"]
