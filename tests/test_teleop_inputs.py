"""Teleop inputs: deadman and timeout gating, gamepad/keyboard mappings, script files, the
shipped random-user session, and the offline `run_script`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.teleop.config import TeleopConfig
from services.teleop.controller import (
    STATUS_DEADMAN,
    STATUS_INPUT_LOST,
    TeleopController,
    TwistSample,
    gate_twist,
    run_script,
)
from services.teleop.inputs import (
    GamepadMapping,
    LatestTwist,
    ScriptSource,
    gamepad_twist,
)
from services.teleop.qp import STATUS_OK
from services.teleop.session import OtherInputs
from shared.robot_description import load_arm
from shared.teleop_script import (
    RANDOM_USER_PATH,
    ScriptError,
    TwistScript,
    load_script,
    random_user_script,
    save_script,
)

ARM = load_arm()
CFG = TeleopConfig(time_limit_s=None)
V = np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0])


# --- gating ----------------------------------------------------------------------------------
def test_gate_passes_a_fresh_held_twist() -> None:
    v, status = gate_twist(TwistSample(V, True, 1.0), 1.05, CFG)
    assert status == STATUS_OK and np.array_equal(v, V)


@pytest.mark.parametrize(
    ("sample", "now", "status"),
    [
        (None, 0.0, STATUS_INPUT_LOST),
        (TwistSample(V, True, 1.0), 1.0 + CFG.input_timeout_s + 1e-3, STATUS_INPUT_LOST),
        (TwistSample(V, False, 1.0), 1.0, STATUS_DEADMAN),
        (TwistSample(np.array([np.nan, 0, 0, 0, 0, 0]), True, 1.0), 1.0, STATUS_INPUT_LOST),
        (TwistSample(np.zeros(5), True, 1.0), 1.0, STATUS_INPUT_LOST),
    ],
)
def test_gate_zeroes_with_reason(sample: TwistSample | None, now: float, status: str) -> None:
    v, got = gate_twist(sample, now, CFG)
    assert got == status and np.array_equal(v, np.zeros(6))


def test_gate_clips_speeds() -> None:
    v, _ = gate_twist(TwistSample(np.array([10.0, 0, 0, 0, 3.0, 4.0]), True, 0.0), 0.0, CFG)
    assert np.isclose(np.linalg.norm(v[:3]), CFG.max_angular_speed)
    assert np.isclose(np.linalg.norm(v[3:]), CFG.max_linear_speed)
    assert np.allclose(v[3:] / np.linalg.norm(v[3:]), [0, 0.6, 0.8])


def test_deadman_release_stops_at_once() -> None:
    controller = TeleopController(ARM, CFG)
    for k in range(20):
        tick = controller.step(TwistSample(V, True, k * CFG.dt), k * CFG.dt)
    assert tick.status == STATUS_OK and np.linalg.norm(tick.qdot) > 0
    q_held = controller.q_d.copy()
    tick = controller.step(TwistSample(V, False, 0.2), 0.2)
    assert tick.status == STATUS_DEADMAN
    assert np.array_equal(tick.qdot, np.zeros(7)) and np.array_equal(tick.q_d, q_held)


def test_lost_stream_stops_after_the_timeout() -> None:
    latest = LatestTwist()
    controller = TeleopController(ARM, CFG)
    latest.put(V, True, arrival_s=0.0)
    statuses = []
    for k in range(30):  # the last sample arrived at t = 0; ticks run on for 0.3 s
        t = k * CFG.dt
        statuses.append(controller.step(latest.read(t), t).status)
    n_ok = round(CFG.input_timeout_s / CFG.dt) + 1
    assert statuses[:n_ok] == [STATUS_OK] * n_ok
    assert set(statuses[n_ok:]) == {STATUS_INPUT_LOST}
    q = controller.q_d.copy()
    assert np.array_equal(controller.step(latest.read(1.0), 1.0).q_d, q)


# --- gamepad and keyboard --------------------------------------------------------------------
def pad(axes: dict[int, float] | None = None, lb: bool = True) -> tuple:
    a = [0.0, 0.0, -1.0, 0.0, 0.0, -1.0]  # SDL: triggers rest at -1
    for i, v in (axes or {}).items():
        a[i] = v
    buttons = [False] * 11
    buttons[4] = lb
    return a, buttons, [(0, 0)]


def test_gamepad_at_rest_is_zero() -> None:
    twist, deadman = gamepad_twist(*pad(), GamepadMapping())
    assert deadman and np.array_equal(twist, np.zeros(6))


def test_gamepad_stick_maps_to_linear_velocity() -> None:
    m = GamepadMapping()
    twist, _ = gamepad_twist(*pad({1: -1.0}), m)  # left stick fully up
    assert np.allclose(twist, [0, 0, 0, m.linear_speed, 0, 0])
    twist, _ = gamepad_twist(*pad({5: 1.0}), m)  # right trigger fully pressed
    assert np.allclose(twist, [0, 0, 0, 0, 0, m.linear_speed])
    twist, _ = gamepad_twist(*pad({3: 1.0}), m)  # right stick right
    assert np.allclose(twist, [m.angular_speed, 0, 0, 0, 0, 0])


def test_gamepad_deadzone_and_deadman() -> None:
    m = GamepadMapping()
    twist, _ = gamepad_twist(*pad({0: 0.5 * m.deadzone, 1: -0.5 * m.deadzone}), m)
    assert np.array_equal(twist, np.zeros(6))
    twist, deadman = gamepad_twist(*pad({1: -1.0}, lb=False), m)
    assert not deadman and np.array_equal(twist, np.zeros(6))
    v, status = gate_twist(TwistSample(twist, deadman, 0.0), 0.0, CFG)
    assert status == STATUS_DEADMAN and not v.any()


def test_gamepad_with_missing_axes_is_safe() -> None:
    twist, deadman = gamepad_twist([], [], [], GamepadMapping())
    assert not deadman and np.array_equal(twist, np.zeros(6))


# --- script files ----------------------------------------------------------------------------
def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_json_script_hold_and_linear(tmp_path: Path) -> None:
    doc = {
        "format": "flextrack-teleop-script", "version": 1, "interpolation": "linear",
        "samples": [
            {"t": 0.0, "twist": [0, 0, 0, 0, 0, 0]},
            {"t": 1.0, "twist": [0, 0, 0, 0.1, 0, 0], "deadman": False},
            {"t": 2.0, "twist": [0, 0, 0, 0.1, 0, 0]},
        ],
    }  # fmt: skip
    script = load_script(write(tmp_path, "s.json", json.dumps(doc)))
    assert script.duration_s == 2.0
    twist, deadman = script.sample_at(0.5)
    assert np.allclose(twist[3], 0.05) and deadman
    assert script.sample_at(1.5)[1] is False  # deadman held from the previous sample
    assert script.sample_at(2.01) is None and script.sample_at(-0.1) is None
    held = replace(script, interpolation="hold")
    assert held.sample_at(0.5)[0][3] == 0.0


def test_csv_script(tmp_path: Path) -> None:
    text = "t,wx,wy,wz,vx,vy,vz,deadman\n0,0,0,0,0.05,0,0,1\n0.5,0,0,0,0,0.05,0,false\n"
    script = load_script(write(tmp_path, "s.csv", text))
    assert script.interpolation == "hold" and script.duration_s == 0.5
    assert np.allclose(script.sample_at(0.2)[0], [0, 0, 0, 0.05, 0, 0])
    assert script.deadman.tolist() == [True, False]
    lin = load_script(write(tmp_path, "l.csv", "# interpolation: linear\n" + text))
    assert lin.interpolation == "linear"


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("a.json", "{not json", "not valid JSON"),
        ("a.json", '{"samples": []}', "non-empty list"),
        ("a.json", '{"format": "other", "samples": [{"t": 0, "twist": [0,0,0,0,0,0]}]}', "format"),
        ("a.json", '{"samples": [{"t": 0, "twist": [0,0,0]}]}', "6 numbers"),
        ("a.json", '{"samples": [{"t": 0, "twist": [0,0,0,0,0,"x"]}]}', "numbers"),
        ("a.json", '{"samples": [{"t": 0, "twist": [0,0,0,0,0,NaN]}]}', "finite"),
        ("a.json", '{"samples": [{"t": 0, "twist": [0,0,0,0,0,0], "deadman": 1}]}', "true/false"),
        ("a.json", '{"samples": [{"t": 1, "twist": [0,0,0,0,0,0]}, '
                   '{"t": 1, "twist": [0,0,0,0,0,0]}]}', "increase strictly"),
        ("a.json", '{"interpolation": "cubic", "samples": [{"t": 0, "twist": [0,0,0,0,0,0]}]}',
         "interpolation"),
        ("a.csv", "t,vx\n0,1\n", "header"),
        ("a.csv", "t,wx,wy,wz,vx,vy,vz,deadman\n0,0,0,0,0,0,0\n", "8 columns"),
        ("a.csv", "t,wx,wy,wz,vx,vy,vz,deadman\n0,0,0,0,0,0,0,maybe\n", "deadman"),
        ("a.csv", "t,wx,wy,wz,vx,vy,vz,deadman\n", "no samples"),
        ("a.txt", "", ".json or .csv"),
    ],
)  # fmt: skip
def test_script_validation_errors(tmp_path: Path, name: str, text: str, match: str) -> None:
    with pytest.raises(ScriptError, match=match):
        load_script(write(tmp_path, name, text))


def test_missing_script_file(tmp_path: Path) -> None:
    with pytest.raises(ScriptError, match="cannot read"):
        load_script(tmp_path / "nope.json")


def test_save_load_roundtrip(tmp_path: Path) -> None:
    script = random_user_script(seed=3, duration_s=10.0)
    back = load_script(save_script(script, tmp_path / "r.json"))
    assert back.interpolation == script.interpolation
    assert np.allclose(back.t, script.t, atol=1e-4) and np.allclose(
        back.twist, script.twist, atol=1e-5
    )
    assert np.array_equal(back.deadman, script.deadman)


def test_script_source_plays_in_real_time() -> None:
    script = TwistScript(np.array([0.0, 1.0]), np.array([V, np.zeros(6)]), np.array([True, True]))
    source = ScriptSource(script)
    assert np.array_equal(source.read(100.0).twist, V)  # t0 = first read
    assert source.read(100.5).time_s == 100.5
    assert not source.finished(100.9)
    assert source.read(101.2) is None and source.finished(101.2)


# --- the shipped random-user session -----------------------------------------------------------
def test_shipped_random_user_is_the_seeded_generator_output() -> None:
    shipped = load_script(RANDOM_USER_PATH)
    generated = random_user_script()
    assert np.allclose(shipped.t, generated.t, atol=1e-4)
    assert np.allclose(shipped.twist, generated.twist, atol=1e-5)
    assert np.array_equal(shipped.deadman, generated.deadman)
    assert 25.0 <= shipped.duration_s <= 60.0
    assert (~shipped.deadman).any(), "the user lets go of the deadman now and then"
    moving = shipped.twist[np.linalg.norm(shipped.twist, axis=1) > 0]
    directions = moving[:, 3:][np.linalg.norm(moving[:, 3:], axis=1) > 0]
    assert np.all(directions.max(axis=0) > 0) and np.all(directions.min(axis=0) < 0)
    assert np.abs(moving[:, :3]).max() > 0, "it turns the wrist too"


def check_session_run(script: TwistScript) -> None:
    run = run_script(script, ARM, CFG)
    assert np.all(np.isfinite(run.q_d))
    assert np.all(run.q_d >= ARM.lower) and np.all(run.q_d <= ARM.upper)
    ok = np.array([s == STATUS_OK for s in run.status])
    assert set(run.status) <= {STATUS_OK, STATUS_DEADMAN}
    moving = ok & (np.linalg.norm(run.v_d, axis=1) > 1e-3)
    assert np.all(run.alpha[moving] > 0.95), "a feasible session needs no scaling"
    q_prev = np.vstack([run.start, run.q_d[:-1]])
    achieved = np.einsum("nij,nj->ni", np.array([ARM.jacobian(q) for q in q_prev]), run.qdot)
    err = np.linalg.norm(achieved[moving] - run.v_d[moving], axis=1)
    assert err.max() < 0.01 * np.linalg.norm(run.v_d[moving], axis=1).max()


def test_random_user_session_start_is_feasible() -> None:
    shipped = load_script(RANDOM_USER_PATH)
    n = int(np.searchsorted(shipped.t, 8.0))
    check_session_run(TwistScript(shipped.t[:n], shipped.twist[:n], shipped.deadman[:n], "linear"))


@pytest.mark.slow
def test_whole_random_user_session_is_feasible() -> None:
    check_session_run(load_script(RANDOM_USER_PATH))


def test_run_script_is_deterministic() -> None:
    script = random_user_script(seed=11, duration_s=4.0)
    a = run_script(script, ARM, CFG)
    b = run_script(script, ARM, CFG)
    assert a.q_d.shape == (int(np.floor(script.duration_s * 100 + 1e-9)) + 1, 7)
    assert np.array_equal(a.q_d, b.q_d) and a.status == b.status
    assert np.allclose(a.t[1] - a.t[0], CFG.dt)


def test_other_inputs_counts_only_twists_this_process_did_not_send() -> None:
    from shared.codec import decode, encode
    from shared.messages import Twist, now

    others = OtherInputs(memory=3)
    mine = [Twist(seq=k, stamp=now() + k, twist=np.zeros(6), deadman=False) for k in range(4)]
    for msg in mine:
        others.sent(msg.stamp)
    echoed = [decode(encode(m), Twist, {}) for m in mine[1:]]  # our own, back off the wire
    assert not any(others.received(m.stamp, 5.0) for m in echoed) and others.seen == 0
    assert others.received(mine[0].stamp, 6.0)  # forgotten: older than the memory
    assert others.received(mine[-1].stamp + 0.5, 7.0) and others.seen == 2
    assert others.first_s == 6.0
