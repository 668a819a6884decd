"""`flextrack bench realtime`: the whole teleop chain, end to end, idle and under a CPU hog.

    scripted twists -> teleop QP -> BRNN stream -> robot in real-time (feedforward) mode

Each phase runs `run_compensated` (the teleop study's own loop) for S s on a fresh random-user
script. The hog phase first starts one busy process pinned to one core (bounded in time,
stopped at the end). The watched phase (`--watched`) runs the idle phase's script again with
what a user adds to a live run, the `--record` recorder and one extra subscriber on
flextrack/** (tools/observe.py `watching`): `watched_extra_fallback_pct` is its fallback count
minus the idle phase's, in % of the ticks (issue 27: within 0.1 %). Per index n the run keeps
when q_d(n), q_f(n) and the robot's state for n were seen, so every hop has its own latency,
and `fallback_share_by_slack` tells which jitter-buffer slack D would have avoided how many
fallbacks (how DEFAULT_SLACK was chosen).
All clocks are time.time() on one host.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop import settle, stream_lookahead, teleop_info
from services.coordinator.runs.host_stalls import HostStallProbe
from services.coordinator.runs.slack import resolve_slack
from services.coordinator.runs.teleop import unfaulted
from services.coordinator.runs.teleop_compensated import run_compensated
from services.coordinator.science.realtime import RealtimeRun, attribute_to_host
from shared.realtime import normal_priority
from shared.robot_description import load_arm
from shared.robot_endpoint import RATE_HZ
from shared.teleop_script import random_user_script

HOG_CODE = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end:\n    pass\n"


def start_cpu_hog(seconds: float, core: int = 0) -> subprocess.Popen:
    """One busy-looping process pinned to `core`; it exits by itself after `seconds`."""
    with normal_priority():  # a FIFO hog would take the core from the chain, not share it
        proc = subprocess.Popen([sys.executable, "-c", HOG_CODE.format(s=float(seconds))])
    with contextlib.suppress(AttributeError, OSError):  # not Linux / no such core: unpinned
        os.sched_setaffinity(proc.pid, {core})
    return proc


def _ms(values: list[float]) -> dict:
    if not values:
        return {}
    a = np.asarray(values) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": len(a),
    }


def _levels(run: RealtimeRun, fallback: np.ndarray) -> dict[str, int]:
    """Ticks per feedforward level; coordinator mode: a late q_f is always the baseline."""
    if run.levels:
        return run.levels
    return {"learned": int((~fallback).sum()), "linear": 0, "none": int(fallback.sum())}


def analyse(run: RealtimeRun, twists: list[float], lookahead: int, slack: int) -> dict:
    """Fallback share, lost samples and per-hop latencies of one run (see module doc)."""
    t = run.timing
    desired_at, stamp = t.get("desired_at", {}), t.get("desired_stamp", {})
    ff_at, sent, applied = t.get("feedforward_at", {}), t.get("sent_at", {}), t["applied_stamp"]
    tw = np.asarray(twists)

    def twist_before(s: float) -> float | None:
        """The newest twist published before s; None before the first and after the script
        ended (the teleop then publishes q_d for its tail with no twist behind it)."""
        i = int(np.searchsorted(tw, s, side="right")) - 1
        if i < 0 or s > tw[-1] + 1.0 / RATE_HZ:
            return None
        return float(tw[i])

    hops: dict[str, list[float]] = {k: [] for k in (
        "twist_to_desired", "desired_to_coordinator", "inference_round_trip",
        "feedforward_margin_at_robot", "reference_delay", "end_to_end",
    )}  # fmt: skip
    margins = []
    for n in sorted(applied):
        if n not in desired_at:
            continue
        tw_n = twist_before(stamp[n])
        if tw_n is not None:
            hops["twist_to_desired"].append(stamp[n] - tw_n)
            hops["end_to_end"].append(applied[n] - tw_n)
        hops["desired_to_coordinator"].append(desired_at[n] - stamp[n])
        if n in ff_at and n + lookahead in desired_at:
            hops["inference_round_trip"].append(ff_at[n] - desired_at[n + lookahead])
        hops["reference_delay"].append(applied[n] - desired_at[n])
        margin = applied[n] - sent[n] if n in sent else -np.inf  # never sent: late for any D
        margins.append(margin)
        if np.isfinite(margin):
            hops["feedforward_margin_at_robot"].append(margin)
    fallback = np.asarray(run.record.fallback, bool)
    m = np.asarray(margins)
    by_slack = {  # with slack D' the robot would play n (D' - D) ticks later (or earlier)
        str(d): float(np.mean(m + (d - slack) / RATE_HZ <= 0)) if len(m) else None
        for d in range(0, 11)
    }
    levels = _levels(run, fallback)
    return {
        "ticks": len(fallback),
        "fallback_ticks": int(fallback.sum()),
        "fallback_share": float(fallback.mean()) if len(fallback) else None,
        # ticks with no feedforward at all (q_f = q_d): the learned q_f late and no linear
        # filter at the robot to stand in for it
        "baseline_share": levels["none"] / max(sum(levels.values()), 1),
        "feedforward_levels": levels,
        "lost_samples": int(sum(run.lost.values())),
        "lost": run.lost,
        "robot_missed_ticks": run.robot_missed_ticks,
        "end_to_end_p99_ms": _ms(hops["end_to_end"]).get("p99_ms"),
        "end_to_end_p50_ms": _ms(hops["end_to_end"]).get("p50_ms"),
        "reference_delay_ticks": run.delay_ticks,
        "control_law": run.mode,
        "hops": {k: _ms(v) for k, v in hops.items()},
        "fallback_share_by_slack": by_slack,
    }


def robot_counters(before: dict, after: dict) -> dict:
    """What the robot itself counted over a phase, from its RobotInfo parameters before and
    after: its tick jitter, the ticks its loop missed (the emulator counts them), and what
    it played. A state lost on the way back shows there as played; a missed tick does not."""
    return {
        "robot_tick_jitter_p99_ms": after.get("tick_jitter_p99_ms"),
        "robot_tick_jitter_max_ms": after.get("tick_jitter_max_ms"),
        "robot_missed_ticks_own_count": (
            after["realtime_missed_ticks"] - before.get("realtime_missed_ticks", 0)
            if "realtime_missed_ticks" in after
            else None
        ),
        "robot_playout": {
            k.removeprefix("feedforward_"): after[k] - before.get(k, 0)
            for k in after
            if k.startswith("feedforward_")
        },
    }


def teleop_counters(before: dict, after: dict, lost: dict) -> dict:
    """The teleop loop over a phase (its TeleopInfo before and after), and the samples lost
    on the way: a gap in q_d the teleop skipped itself (a stall longer than it makes up)
    is a missed tick of the teleop, not a lost sample."""
    loop = {k: after.get(k, 0) - before.get(k, 0) for k in ("ticks", "missed", "skipped")}
    loop["miss_share"] = loop["missed"] / loop["ticks"] if loop["ticks"] else None
    skipped_gaps = min(lost.get("desired", 0), loop["skipped"])
    return {"teleop_loop": loop, "lost_samples": int(sum(lost.values())) - skipped_gaps}


def _phase(
    env: Live, seconds: float, gain: float, lookahead: int, slack: int, rt_priority: int
) -> dict:
    """One phase: the random user's script (the same every phase) through the live chain."""
    arm = load_arm()
    probe = HostStallProbe.start(seconds + 30.0, rt_priority + 1 if rt_priority else 0)
    try:
        settle(env, arm.home)
        script = random_user_script(seed=11, duration_s=seconds)
        twists: list[float] = []
        before = env.robot.info(refresh=True).parameters
        teleop_before = teleop_info(env).parameters
        t0 = time.monotonic()
        run = unfaulted(run_compensated(  # a faulted robot's phase measures nothing
            env, script, gain, lookahead, tail_s=0.5, log=lambda _m: None, slack=slack,
            twists=twists, rt_priority=rt_priority or None,
        ))  # fmt: skip
        host = probe.stop()
    finally:
        probe.stop()  # already stopped after a finished run: a no-op
    out = analyse(run, twists, lookahead, slack)
    out["wall_s"] = time.monotonic() - t0
    out["host_stalls"] = host
    out["attributed_to_host"] = attribute_to_host(
        run.fallback_at(), run.timing.get("robot_missed_at", []), host
    )
    out |= robot_counters(before, env.robot.info(refresh=True).parameters)
    return out | teleop_counters(teleop_before, teleop_info(env).parameters, run.lost)


def bench_realtime(
    env: Live,
    seconds: float,
    slack: int | None,
    gain: float,
    hog_core: int = 0,
    rt_priority: int = 0,
    log: Callable[[str], None] = print,
    watch: Callable[[], contextlib.AbstractContextManager] | None = None,
) -> dict:
    """Every phase; returns the bench's JSON object. `slack` None: measured at the start;
    `watch` (a context manager factory, tools/observe.py `watching`) adds the watched phase."""
    arm = load_arm()
    lookahead = stream_lookahead(env)
    slack, slack_choice = resolve_slack(env, lookahead, slack, lambda m: log(f"bench: {m}"))
    out: dict = {
        "seconds": seconds,
        "slack_ticks": slack,
        "slack": slack_choice,
        "lookahead_ticks": lookahead,
        "reference_delay_ms": (lookahead + slack) * 1e3 / RATE_HZ,
        "cpus": os.cpu_count(),
        "rt_priority": rt_priority,
    }
    for phase in ("idle", "watched", "hog") if watch else ("idle", "hog"):
        hog = start_cpu_hog(seconds + 30.0, hog_core) if phase == "hog" else None
        what = f" with a CPU hog pinned to core {hog_core}" if hog else ""
        what += " with the recorder and an extra subscriber" if phase == "watched" else ""
        log(f"bench realtime: {phase} phase, {seconds:.0f} s{what}")
        try:
            with watch() if watch and phase == "watched" else contextlib.nullcontext():
                out[phase] = _phase(env, seconds, gain, lookahead, slack, rt_priority)
        finally:
            if hog is not None:
                hog.terminate()
                hog.wait(timeout=5.0)
        log(
            f"  {phase}: fallback {out[phase]['fallback_share']:.2%} (no feedforward "
            f"{out[phase]['baseline_share'] or 0:.2%}), lost {out[phase]['lost_samples']}, "
            f"robot missed {out[phase]['robot_missed_ticks']} ticks, "
            f"end-to-end p99 {out[phase]['end_to_end_p99_ms']}"
        )
    if watch:
        idle, watched = out["idle"], out["watched"]
        out["watched_extra_fallback_pct"] = 100.0 * (
            watched["fallback_ticks"] / max(watched["ticks"], 1)
            - idle["fallback_ticks"] / max(idle["ticks"], 1)
        )
    env.robot.reset(arm.home)
    return out
