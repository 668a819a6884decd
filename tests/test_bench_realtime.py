"""bench realtime's analysis (services/coordinator/tools/bench_realtime.analyse), on a
synthetic run with known timing, and how it tells lost states from missed ticks: no services."""

from __future__ import annotations

import time

import numpy as np

from services.coordinator.runs.host_stalls import HostStallProbe
from services.coordinator.runs.slack import MARGIN_TICKS, MAX_SLACK, MIN_SLACK, choose_slack
from services.coordinator.science.realtime import (
    RealtimeRecord,
    RealtimeRun,
    after_host_stalls,
    attribute_to_host,
)
from services.coordinator.tools.bench_realtime import analyse, robot_counters, teleop_counters
from shared.messages import JointState
from shared.robot import state_losses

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


def _state(seq: int, tick: int) -> JointState:
    z = np.zeros(7)
    return JointState(seq=seq, stamp=0.0, tick=tick, position=z, velocity=z, applied=z)


def test_state_losses_tell_a_lost_message_from_a_missed_tick():
    # seq 3 lost on the way (tick 12 with it); ticks 15-16 missed by the robot itself; then a
    # robot restart (seq and tick start again): no gap
    seq_tick = [(1, 10), (2, 11), (4, 13), (5, 14), (6, 17), (7, 18), (1, 0), (2, 1)]
    log = [(100.0 + i * TICK, _state(s, t)) for i, (s, t) in enumerate(seq_tick)]
    lost, missed, missed_at = state_losses(log)
    assert (lost, missed) == (1, 2)
    assert missed_at == [100.0 + 4 * TICK]
    # a lost state and a missed tick at the same spot: one each
    both = [(0.0, _state(1, 1)), (0.01, _state(3, 5))]
    assert state_losses(both)[:2] == (1, 2)


def test_missed_ticks_and_fallbacks_are_matched_to_host_stalls():
    # robot applies n at 100 + n * TICK; it missed ticks before n = 300 and fell back at
    # 100, 101 (after a cluster of 12 + 9 ms host stalls) and 400 (after 6 ms of them:
    # too little to explain it)
    run, _ = _run(ticks=500, tail=0, feedforward_late={100, 101, 400})
    applied = run.timing["applied_stamp"]
    run.timing["robot_missed_at"] = [applied[300]]
    host = {"stalls": [[applied[100] - 0.15, 12.0], [applied[100] - 0.1, 9.0],
                       [applied[300] - 0.05, 6.0], [applied[400] - 0.1, 6.0]]}  # fmt: skip
    out = attribute_to_host(run.fallback_at(), run.timing["robot_missed_at"], host)
    assert out == {"robot_missed_stretches": 1, "robot_missed_after_host_stall": 1,
                   "fallback_ticks": 3, "fallback_after_host_stall": 2}  # fmt: skip
    assert after_host_stalls([1.0], None, 0.1, 5.0) == 0


def test_host_stall_probe_reports_its_wakes_and_stops_on_request():
    probe = HostStallProbe.start(seconds=30.0, priority=0)
    time.sleep(0.5)
    t0 = time.monotonic()
    report = probe.stop()
    assert time.monotonic() - t0 < 3.0  # asked to stop, not run out its 30 s
    assert report is not None and report["wakes"] > 100
    assert report["late_over_5ms"] >= report["late_over_10ms"] >= report["late_over_20ms"]
    assert probe.stop() is report and probe.proc.returncode is not None


def test_robot_counters_are_the_phase_difference():
    before = {"realtime_missed_ticks": 4, "feedforward_played": 100, "feedforward_late": 1}
    after = {"realtime_missed_ticks": 10, "feedforward_played": 6100, "feedforward_late": 3,
             "tick_jitter_p99_ms": 0.3}  # fmt: skip
    out = robot_counters(before, after)
    assert out["robot_missed_ticks_own_count"] == 6
    assert out["robot_playout"] == {"played": 6000, "late": 2}
    assert robot_counters({}, {})["robot_missed_ticks_own_count"] is None  # an RR bridge


def test_gaps_the_teleop_skipped_itself_are_not_lost_samples():
    before, after = {"ticks": 10, "skipped": 1}, {"ticks": 6010, "skipped": 4, "missed": 5}
    out = teleop_counters(before, after, {"desired": 5, "feedforward": 1, "robot_states": 0})
    assert out["teleop_loop"] == {"ticks": 6000, "missed": 5, "skipped": 3, "miss_share": 5 / 6000}
    assert out["lost_samples"] == 3  # 2 q_d gaps and 1 q_f that nobody skipped
    assert teleop_counters({}, {}, {"desired": 2})["lost_samples"] == 2


def test_slack_covers_the_measured_round_trips_within_its_bound():
    """D = the ticks the 99.9th-percentile round trip needs plus a margin, within the bound;
    the bound's top when the probe got nothing back."""
    rng = np.random.default_rng(2)
    fast = rng.uniform(0.002, 0.012, 5000)  # 12 ms at most: 2 ticks + the margin
    assert choose_slack(fast) == 2 + MARGIN_TICKS
    slow = np.concatenate([fast, rng.uniform(0.035, 0.045, 50)])  # 1 % at 35-45 ms
    assert choose_slack(slow) == 5 + MARGIN_TICKS
    assert choose_slack(np.full(100, 0.0005)) == MIN_SLACK
    assert choose_slack(np.full(100, 0.5)) == MAX_SLACK
    assert choose_slack(np.full(100, np.nan)) == MAX_SLACK
