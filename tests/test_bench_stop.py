"""`flextrack bench stop`'s pure parts: the key script and the per-event stop numbers."""

from __future__ import annotations

import numpy as np

from services.coordinator.tools.bench_stop import key_script, stop_metrics
from shared.messages import FLAG_STOPPED, JointState


def test_the_script_presses_and_lets_go_as_asked() -> None:
    script, events = key_script(3, 2, press_s=1.0, pause_s=0.5, speed=0.05)
    assert [k for k, _ in events] == ["release"] * 3 + ["space"] * 2
    for _, t in events:  # held just before the event, nothing held from it on
        before, after = script.sample_at(t - 0.005), script.sample_at(t)
        assert before[1] and np.abs(before[0]).max() == 0.05
        assert not after[1] and not after[0].any()


def test_stop_metrics_on_a_coasting_arm() -> None:
    """The arm moves at 0.2 rad/s, is held 20 ms after the event, decelerates over 50 ms."""
    states, q = [], 0.0
    for k in range(150):
        t = k * 0.01
        v = 0.2 if t < 1.02 else max(0.0, 0.2 - 4.0 * (t - 1.02))
        q += v * 0.01
        pos = np.full(7, q)
        flags = FLAG_STOPPED if t >= 1.02 else 0
        lead = np.linspace(0.01, 0.07, 7) if t < 1.02 else 0.0  # the setpoint ran ahead
        states.append(JointState(seq=k, stamp=t, tick=k, position=pos, velocity=np.full(7, v),
                                 applied=pos + lead, flags=flags))  # fmt: skip
    limit = np.array([1.0, 1.0, 1.0, 1.0, 4.0, 4.0, 4.0])
    m = stop_metrics(states, t_event=1.0, t_next=1.45, velocity_limit=limit)
    assert abs(m["lead_mrad"] - 40.0) < 1e-6 and abs(m["return_ms"] - 40.0) < 1e-6  # joint 3
    assert abs(m["to_hold_ms"] - 20) < 1e-6
    assert 50 < m["to_stop_ms"] < 80  # below 0.05 rad/s from t = 1.06 on
    assert 4.0 < m["drift_mrad"] < 12.0 and m["speed_rad_s"] == 0.2
