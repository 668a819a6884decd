"""`flextrack bench stop`: does the arm stop when the operator lets go, on the live stack?

    scripted key presses -> teleop QP -> BRNN stream -> robot (feedforward mode, L + D delay)
                            teleop --StopCommand--> robot (no delay)

The coordinator plays a keyboard of a terminal that reports key releases (the kitty
protocol): each press holds one linear key (w/s/a/d/r/f in turn, so the arm stays near home)
for `press_s`, then lets go ("release") or presses Space ("space") and waits `pause_s`. Both
reach the teleop service as the twist of no held key (Space forgets every held key), which is
what makes it send the stop. Per stop event, on the robot's own JointStates (time.time()
stamps, one host):

- `to_hold_ms`: event -> the first state the robot held (FLAG_STOPPED): the stop command;
- `to_stop_ms`: event -> the arm stopped, every joint slower than STOP_SPEED for STOP_WINDOW_S
  (the issue's definition of "stopped", on the measured link velocity);
- `drift_mrad`: the most-moving joint's largest distance, after the event and before the next
  press, from where it was at the event;
- `speed_rad_s`: the fastest joint at the event; the three numbers above summarise only the
  events where the arm moved (faster than STOP_SPEED), `<kind>_events` says how many;
- `lead_mrad`, `return_ms`: how far the applied setpoint was ahead of the link at the event
  (the joint with the longest return), and the time it takes to step back to the link at the
  arm's velocity limit (the safety filter's and the servo's own cap): a slow position servo
  needs that lead to move the arm at all, and until the setpoint is back the arm is still
  driven on, so no stop takes less (a floor of the physics, not of the stop command).

The event's time is when the bench saw the first twist of no held key (its own subscriber on
teleop/twist, by the twist's seq: a loaded host skips player ticks, so the list of
publication times alone does not say which tick is which).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import zenoh

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop import settle, stream_lookahead
from services.coordinator.clients.teleop_relay import RobotStates, drain
from services.coordinator.runs.teleop import unfaulted
from services.coordinator.runs.teleop_compensated import run_compensated
from services.coordinator.science.teleop import reference_delay_ms
from shared import keys
from shared.codec import decode
from shared.messages import FLAG_STOPPED, JointState, Twist
from shared.robot_description import load_arm
from shared.robot_endpoint import RATE_HZ
from shared.teleop_script import TwistScript

STOP_SPEED = 0.05  # rad/s: every joint slower than this ...
STOP_WINDOW_S = 0.2  # ... for this long: the arm has stopped
KEYS = ((3, 1.0), (3, -1.0), (4, 1.0), (4, -1.0), (5, 1.0), (5, -1.0))  # w s a d r f


def key_script(
    releases: int, spaces: int, press_s: float, pause_s: float, speed: float, lead_s: float = 1.0
) -> tuple[TwistScript, list[tuple[str, float]]]:
    """The presses as a twist script (hold interpolation) and the stop events (kind, t s):
    `releases` releases, then `spaces` Space presses while the key is still held."""
    t, twist, deadman, events = [0.0], [np.zeros(6)], [False], []
    now = lead_s
    for i, kind in enumerate(["release"] * releases + ["space"] * spaces):
        axis, sign = KEYS[i % len(KEYS)]
        v = np.zeros(6)
        v[axis] = sign * speed
        t += [now, now + press_s]
        twist += [v, np.zeros(6)]
        deadman += [True, False]
        events.append((kind, now + press_s))
        now += press_s + pause_s
    t.append(now)
    twist.append(np.zeros(6))
    deadman.append(False)
    script = TwistScript(np.array(t), np.array(twist), np.array(deadman), "hold", "bench stop")
    return script, events


def stop_metrics(
    states: list[JointState], t_event: float, t_next: float, velocity_limit: np.ndarray
) -> dict:
    """to_hold_ms, to_stop_ms, drift_mrad, lead_mrad and return_ms of one stop event at wall
    time `t_event`, from the robot's states (by their stamps) up to `t_next` (the next press),
    `velocity_limit` (rad/s) the arm's."""
    stamps = np.array([s.stamp for s in states])
    before = np.flatnonzero(stamps <= t_event)
    after = np.flatnonzero((stamps > t_event) & (stamps < t_next))
    if not len(before) or not len(after):
        return {}
    q0 = states[before[-1]].position
    window = [states[i] for i in after]
    held = next((s.stamp for s in window if s.flags & FLAG_STOPPED), None)
    slow = np.array([np.all(np.abs(s.velocity) < STOP_SPEED) for s in window])
    t = stamps[after]
    stopped = None
    for i in range(len(window)):
        rest = t >= t[i]
        span = rest & (t <= t[i] + STOP_WINDOW_S)
        if t[-1] - t[i] >= STOP_WINDOW_S and slow[span].all():
            stopped = t[i]
            break
    drift = max(float(np.max(np.abs(s.position - q0))) for s in window)
    lead = np.abs(states[before[-1]].applied - q0)
    back = int(np.argmax(lead / velocity_limit))
    return {
        "lead_mrad": float(lead[back]) * 1e3,
        "return_ms": float(lead[back] / velocity_limit[back]) * 1e3,
        "to_hold_ms": None if held is None else (held - t_event) * 1e3,
        "to_stop_ms": None if stopped is None else (stopped - t_event) * 1e3,
        "drift_mrad": drift * 1e3,
        "speed_rad_s": float(np.max(np.abs(states[before[-1]].velocity))),
    }


class _TwistTimes:
    """When each scripted twist (by its seq - 1: the script tick) reached the bench."""

    def __init__(self, session: zenoh.Session, robot: str):
        self.at: dict[int, float] = {}
        self._sub = session.declare_subscriber(
            keys.teleop_twist(robot), zenoh.handlers.RingChannel(8192)
        )
        self._thread = drain(self._sub, self._on_twist, "bench-twists")

    def _on_twist(self, payload: bytes) -> None:
        self.at.setdefault(decode(payload, Twist).seq - 1, time.time())

    def first_at_or_after(self, k: int, until: int) -> float | None:
        return next((self.at[i] for i in range(k, until) if i in self.at), None)

    def close(self) -> None:
        self._sub.undeclare()
        self._thread.join(timeout=1.0)


def _summary(values: list[float | None]) -> dict:
    got = [v for v in values if v is not None]
    out: dict = {"n": len(values), "missing": len(values) - len(got)}
    if got:
        a = np.asarray(got)
        out |= {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}  # fmt: skip
    return out


def bench_stop(
    env: Live,
    releases: int,
    spaces: int,
    gain: float,
    slack: int,
    press_s: float = 1.0,
    pause_s: float = 0.8,
    speed: float = 0.05,
    log: Callable[[str], None] = print,
) -> dict:
    """Play the key script through the live chain with BRNN compensation; the stop numbers."""
    script, events = key_script(releases, spaces, press_s, pause_s, speed)
    lookahead = stream_lookahead(env)
    arm = load_arm()
    settle(env, arm.home)
    states = RobotStates(env.node.session, env.robot.robot, len(arm.joint_names))
    seen = _TwistTimes(env.node.session, env.robot.robot)
    log(f"bench stop: {releases} releases + {spaces} Space presses, {script.duration_s:.0f} s")
    try:
        run = unfaulted(run_compensated(env, script, gain, lookahead, log=log, slack=slack))
    finally:
        states.close()
        seen.close()
    per: dict[str, list[dict]] = {"release": [], "space": []}
    robot_states = [s for _, s in states.log]
    for kind, t in events:
        k, k_next = round(t * RATE_HZ), round((t + pause_s) * RATE_HZ)
        t_event, t_next = seen.first_at_or_after(k, k_next), seen.first_at_or_after(k_next, 10**9)
        if t_event is not None:
            metrics = stop_metrics(robot_states, t_event, t_next or np.inf, arm.velocity_limit)
            per[kind].append(metrics)
    return _report(per, run, lookahead + slack, speed)


def _report(per: dict[str, list[dict]], run, delay: int, speed: float) -> dict:
    out: dict = {
        "key_speed_m_s": speed,
        "reference_delay_ticks": delay,
        "reference_delay_ms": reference_delay_ms(run),
        "fallback_ticks": int(sum(run.record.fallback)),
        "stop_speed_rad_s": STOP_SPEED,
        "stop_window_s": STOP_WINDOW_S,
    }
    for kind, rows in per.items():
        # a stop is measured on an arm that moves: on a loaded host the stream's anchor can
        # add a second of delay (feedforward_mode.py), and the arm has not started at the event
        moving = [r for r in rows if r.get("speed_rad_s", 0.0) > STOP_SPEED]
        out[f"{kind}_events"] = {"timed": len(rows), "arm_moving": len(moving)}
        for what in ("to_hold_ms", "to_stop_ms", "drift_mrad", "lead_mrad", "return_ms"):
            out[f"{kind}_{what}"] = _summary([r.get(what) for r in moving])
        out[f"{kind}_speed_rad_s"] = _summary([r.get("speed_rad_s") for r in rows])
    rel, space = out["release_to_stop_ms"], out["space_to_stop_ms"]
    out["release_to_stop_ms_p99"] = rel.get("p99")
    out["space_to_stop_ms_p99"] = space.get("p99")
    out["release_to_hold_ms_p99"] = out["release_to_hold_ms"].get("p99")
    out["release_return_ms_p99"] = out["release_return_ms"].get("p99")
    drift = [out[f"{k}_drift_mrad"].get("max") for k in per]
    out["drift_mrad_max"] = max((d for d in drift if d is not None), default=None)
    return out
