"""Teleop benchmarks (pure, no Zenoh): QP solve time and 100 Hz deadline misses.

    >>> benchmark_qp(2000)["p99_ms"]                 # QP solve time over random-user ticks
    >>> measure_deadline_misses(60.0)["miss_share"]  # share of 10 ms ticks that overran

Both drive the real `TeleopController` with the seeded random-user session (looped when
more ticks are asked for than it has), from arm.home. `flextrack bench teleop` reports them.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from services.teleop.config import TeleopConfig
from services.teleop.controller import TeleopController, TwistSample, setpoint_message
from services.teleop.qp import STATUS_OK
from shared.codec import encode
from shared.periodic import run_periodic
from shared.realtime import running_realtime, try_realtime_priority
from shared.robot_description import ArmDescription, load_arm
from shared.teleop_script import TwistScript, random_user_script


def _looped_sample(script: TwistScript, t: float) -> tuple[np.ndarray, bool]:
    s = script.sample_at(t % script.duration_s)
    assert s is not None  # t % duration is always inside [0, duration]
    return s


def benchmark_qp(
    n_ticks: int = 2000,
    config: TeleopConfig | None = None,
    arm: ArmDescription | None = None,
    script: TwistScript | None = None,
    rt_priority: int | None = None,
) -> dict:
    """Solve the QP on n_ticks ticks of the random-user session (as fast as possible) and
    report solve-time percentiles in ms. Ticks with a released deadman skip the QP and are
    not counted; the controller restarts at home whenever the script loops. `rt_priority`
    asks for SCHED_FIFO first (for this whole process, and it stays)."""
    if rt_priority:
        try_realtime_priority(rt_priority)
    config = config or TeleopConfig()
    arm = arm or load_arm()
    script = script or random_user_script()
    controller = TeleopController(arm, config)
    times: list[float] = []
    statuses: dict[str, int] = {}
    k = 0
    period_ticks = int(script.duration_s * config.rate_hz)
    while len(times) < n_ticks:
        if k and k % period_ticks == 0:
            controller.reset()
        t = k * config.dt
        twist, deadman = _looped_sample(script, t)
        tick = controller.step(TwistSample(twist, deadman, t), t)
        k += 1
        if tick.solve_time_s > 0:
            times.append(tick.solve_time_s)
            statuses[tick.status] = statuses.get(tick.status, 0) + 1
    ms = 1e3 * np.array(times)
    return {
        "n_ticks": len(times),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        "ok_share": statuses.get(STATUS_OK, 0) / len(times),
        "statuses": statuses,
        "rt_priority": running_realtime(),
        "config": asdict(config),
    }


def measure_deadline_misses(
    duration_s: float = 60.0,
    config: TeleopConfig | None = None,
    arm: ArmDescription | None = None,
    script: TwistScript | None = None,
    rt_priority: int | None = None,
) -> dict:
    """Run the teleop tick (input gate + QP + integrate + its DesiredSetpoint encoded) in real
    time at config.rate_hz for duration_s and report the share of ticks that missed their
    deadline and the tick work p50/p99 (see shared/periodic.py).
    `rt_priority` asks for SCHED_FIFO first (for this whole process, and it stays)."""
    if rt_priority:
        try_realtime_priority(rt_priority)
    config = config or TeleopConfig()
    arm = arm or load_arm()
    script = script or random_user_script()
    controller = TeleopController(arm, config)
    t0 = time.monotonic()

    def work(k: int, now_s: float) -> None:
        twist, deadman = _looped_sample(script, now_s - t0)
        tick = controller.step(TwistSample(twist, deadman, now_s), now_s)
        encode(setpoint_message(k, tick, controller))  # what the service publishes, less the put

    stats = run_periodic(work, config.dt, lambda: False, duration_s)
    return {
        "duration_s": duration_s, "rate_hz": config.rate_hz, "rt_priority": running_realtime(),
        **stats.summary(),
    }  # fmt: skip
