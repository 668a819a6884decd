"""Unit tests of the series-elastic arm model (no Zenoh).

The first half checks the shared physics on the `ideal` profile (smooth, repeatable: exact
properties can be asserted); the second half each non-ideal effect of the `baxter` profile.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.robot_emulator import physics as ph
from services.robot_emulator.calibration import (
    baseline_tracking,
    peak_deviation,
    single_joint_sinusoid,
    sinusoid,
    tracking_errors,
)
from services.robot_emulator.config import EmulatorConfig, plant_config
from services.robot_emulator.sea_arm import SeaArm

E1 = 3  # left_e1
QUIET = plant_config("ideal", noise_std=0.0, velocity_noise_std=0.0)
STEP = 2 * np.pi / 16384  # Baxter's 14-bit link encoder


@pytest.fixture(scope="module")
def quiet_arm():
    with SeaArm(QUIET) as sim:
        yield sim


def test_config_validation():
    with pytest.raises(ValueError, match="physics_hz must be >= 500"):
        EmulatorConfig(physics_hz=200)
    with pytest.raises(ValueError, match="integer multiple"):
        EmulatorConfig(physics_hz=750)
    with pytest.raises(ValueError, match="7 values"):
        EmulatorConfig(spring_stiffness=(1.0, 2.0))
    with pytest.raises(ValueError, match="command_delay_ticks"):
        EmulatorConfig(command_delay_ticks=-1)
    with pytest.raises(ValueError, match="unknown plant"):
        plant_config("rigid")
    assert EmulatorConfig().plant == "baxter"  # the default plant is the realistic one


def test_reset_is_at_rest_without_transient(quiet_arm):
    sim = quiet_arm
    q_rest, qd = sim.reset(sim.arm.home)
    assert np.all(qd == 0)
    # Imperfect gravity compensation: the shoulder sags, but only by a static error.
    assert 0.005 < abs(q_rest[1] - sim.arm.home[1]) < 0.1
    Q, QD = sim.run(np.tile(sim.arm.home, (150, 1)))
    assert np.max(np.abs(Q - q_rest)) < 1e-4
    assert np.max(np.abs(QD)) < 1e-3


def test_step_command_lags_and_settles(quiet_arm):
    sim = quiet_arm
    q_rest, _ = sim.reset(sim.arm.home)
    target = sim.arm.home.copy()
    target[E1] += 0.2
    Q, _ = sim.run(np.tile(target, (300, 1)))
    rise = Q[:, E1] - q_rest[E1]
    # Two ticks of pure delay (command + measurement), then a smooth, slow rise.
    assert np.all(np.abs(rise[:2]) < 1e-6)
    t10 = np.argmax(rise > 0.02) / 100
    t90 = np.argmax(rise > 0.18) / 100
    assert 0.05 < t90 - t10 < 0.6, (t10, t90)
    assert rise.max() < 0.2 * 1.2  # at most 20 % overshoot
    final = rise[-50:]
    assert np.ptp(final) < 2e-3  # settled
    assert abs(final[-1] - 0.2) < 0.02  # static error from gravity comp and friction


def test_joints_are_dynamically_coupled(quiet_arm):
    """Paper Fig. 2: commanding only left_e1 visibly moves joints told to stay still."""
    sim = quiet_arm
    q_c = single_joint_sinusoid(sim.arm, joint=E1, n=600)
    sim.reset(q_c[0])
    Q, _ = sim.run(q_c)
    dev = peak_deviation(Q - Q[0], q_c - q_c[0])
    others = np.delete(dev, E1)
    assert others.max() > 0.005, dev  # visible: several mrad on the shoulder or wrist
    assert dev[E1] > 0.05  # and the commanded joint lags its command


def test_limits_hold_under_aggressive_commands():
    """Bang-bang between (and beyond) the joint limits, with a payload, never leaves them."""
    with SeaArm(replace(QUIET, payload_kg=2.0)) as sim:
        arm = sim.arm
        sim.reset(arm.home)
        span = arm.upper - arm.lower
        for target in (arm.upper + 0.5 * span, arm.lower - 0.5 * span, arm.upper, arm.lower):
            for _ in range(200):
                q_meas, _ = sim.tick(target)
                q, _ = sim.true_state
                assert np.all(q >= arm.lower) and np.all(q <= arm.upper), q
                assert np.all(q_meas >= arm.lower) and np.all(q_meas <= arm.upper)
        # It did get close to the limits (the test is not vacuous).
        assert np.min(np.minimum(q - arm.lower, arm.upper - q)) < 0.1


def test_same_seed_same_inputs_bit_identical():
    cfg = plant_config("ideal", seed=7)
    with SeaArm(cfg) as a, SeaArm(cfg) as b:
        q_c = sinusoid(a.arm, n=200)
        a.reset(q_c[0])
        Qa, QDa = a.run(q_c)
        b.run(q_c[::-1])  # different history first: reset must erase it
        b.reset(q_c[0])
        Qb, QDb = b.run(q_c)
        assert np.array_equal(Qa, Qb) and np.array_equal(QDa, QDb)
    with SeaArm(replace(cfg, seed=8)) as c:
        c.reset(q_c[0])
        Qc, _ = c.run(q_c)
        assert not np.array_equal(Qa, Qc)


@pytest.mark.parametrize("delays,first_affected", [((1, 1), 2), ((0, 0), 0), ((2, 1), 3)])
def test_delays_make_the_plant_strictly_causal(delays, first_affected):
    cfg = replace(QUIET, command_delay_ticks=delays[0], measurement_delay_ticks=delays[1])
    with SeaArm(cfg) as sim:
        base = np.tile(sim.arm.home, (6, 1))
        kicked = base.copy()
        kicked[0, E1] += 0.3
        sim.reset(sim.arm.home)
        Q0, _ = sim.run(base)
        sim.reset(sim.arm.home)
        Q1, _ = sim.run(kicked)
    changed = np.any(Q0 != Q1, axis=1)
    assert not changed[:first_affected].any()
    assert changed[first_affected]


def test_payload_loads_the_shoulder():
    with SeaArm(QUIET) as light, SeaArm(replace(QUIET, payload_kg=2.0)) as heavy:
        home = light.arm.home
        assert abs(heavy.gravity(home)[1]) > abs(light.gravity(home)[1]) + 5.0
        # The servo's gravity model does not know the payload: it sags further.
        sag_light = light.reset(home)[0] - home
        sag_heavy = heavy.reset(home)[0] - home
        assert abs(sag_heavy[1]) > abs(sag_light[1]) + 0.01


def test_baseline_tracking_matches_paper_table1(quiet_arm):
    """Shoulder/elbow l-inf errors of the paper's baseline controller: ~0.05-0.2 rad."""
    sim = quiet_arm
    q_d = sinusoid(sim.arm)  # 2500 samples, all joints
    l2_fb, linf_fb = tracking_errors(baseline_tracking(sim, q_d, k=0.4), q_d)
    assert np.all((linf_fb[:4] > 0.05) & (linf_fb[:4] < 0.2)), linf_fb
    assert np.all((l2_fb[:4] > 1.5) & (l2_fb[:4] < 6.0)), l2_fb
    _, linf_open = tracking_errors(baseline_tracking(sim, q_d, k=0.0), q_d)
    assert np.all(linf_fb < linf_open)  # the feedback term helps on every joint


def test_bad_inputs_raise(quiet_arm):
    sim = quiet_arm
    with pytest.raises(ValueError, match="7 finite"):
        sim.tick(np.zeros(6))
    with pytest.raises(ValueError, match="7 finite"):
        sim.tick(np.full(7, np.nan))
    with pytest.raises(ValueError, match="N x 7"):
        sim.run(np.zeros(7))
    with pytest.raises(ValueError, match="outside the joint limits"):
        sim.reset(sim.arm.upper + 0.1)


# ------------------------------------------------------------------ the baxter profile


@pytest.fixture(scope="module")
def baxter():
    with SeaArm(plant_config("baxter", seed=1)) as sim:
        yield sim


def _staircase_width(sim: SeaArm, joint: int = E1) -> float:
    """Quasi-static loop width (rad) of one joint: up and down a staircase, 2 s per level."""
    levels = np.concatenate([np.arange(-0.04, 0.041, 0.01), np.arange(0.03, -0.041, -0.01)])
    sim.reset(sim.arm.home)
    settled = []
    for level in levels:
        target = sim.arm.home.copy()
        target[joint] += level
        Q, _ = sim.run(np.tile(target, (200, 1)))
        settled.append(Q[-50:, joint].mean())
    up, down = np.array(settled[:9]), np.array(settled[8:][::-1])
    return float(np.abs(down - up)[1:-1].mean())


def test_baxter_output_is_quantised_to_14_bits(baxter):
    q_c = sinusoid(baxter.arm, n=300)
    baxter.reset(q_c[0])
    Q, _ = baxter.run(q_c)
    steps = Q / STEP
    assert np.max(np.abs(steps - np.round(steps))) < 1e-6
    assert baxter.parameters()["encoder_step_rad"] == pytest.approx(STEP)


def test_baxter_feedback_is_stale_with_repeated_samples(baxter):
    """Free-running ~95 Hz bridge loops under a 100 Hz client: some ticks see no new sample."""
    q_c = sinusoid(baxter.arm, n=1000)
    baxter.reset(q_c[0])
    Q, _ = baxter.run(q_c)
    repeated = np.all(Q[1:] == Q[:-1], axis=1)[100:]  # in motion: a repeat is a stale sample
    assert 0.01 < repeated.mean() < 0.2, repeated.mean()


def test_baxter_hysteresis_loop_is_wider_than_ideal(baxter):
    with SeaArm(QUIET) as ideal:
        w_ideal = _staircase_width(ideal)
    w_baxter = _staircase_width(baxter)
    assert w_ideal < 1.5e-3, w_ideal  # smooth friction, no play: the loop nearly closes
    assert w_baxter > 4 * w_ideal and w_baxter < 0.03, (w_baxter, w_ideal)  # stiction, play


def test_baxter_static_error_within_published_accuracy(baxter):
    """Integral action holds a pose within 0.5 deg; without it the shoulder sags further."""
    arm = baxter.arm
    pose = arm.home + np.array([0.2, -0.15, 0.2, 0.25, -0.2, 0.2, 0.3])
    path = np.concatenate([np.linspace(arm.home, pose, 300), np.tile(pose, (1000, 1))])
    baxter.reset(arm.home)
    Q, _ = baxter.run(path)
    assert np.all(np.abs(Q[-200:] - pose).mean(axis=0) < np.deg2rad(0.5))
    with SeaArm(replace(plant_config("baxter"), integral_crossover_hz=0.0)) as no_integral:
        no_integral.reset(arm.home)
        Q, _ = no_integral.run(path)
    assert np.abs(Q[-200:] - pose).mean(axis=0).max() > np.deg2rad(0.5)


def test_baxter_speed_cap(baxter):
    arm = baxter.arm
    target = arm.home.copy()
    target[E1] += 0.5
    baxter.reset(arm.home)
    baxter.run(np.tile(target, (100, 1)))
    cap = baxter.parameters()["speed_cap"][E1]
    assert cap == pytest.approx(1.5 * baxter.config.speed_ratio)
    assert baxter.internal_state["setpoint"][E1] <= arm.home[E1] + cap * 1.0 + 1e-9


def _repeats(cfg: EmulatorConfig, n_runs: int = 3) -> np.ndarray:
    with SeaArm(cfg) as sim:
        q_c = sinusoid(sim.arm, n=400)
        runs = []
        for _ in range(n_runs):
            sim.reset(q_c[0])
            runs.append(sim.run(q_c)[0])
    return np.stack(runs)


def test_baxter_repeats_differ_but_the_sequence_is_reproducible():
    cfg = plant_config("baxter", seed=4)
    a, b = _repeats(cfg), _repeats(cfg)
    assert np.array_equal(a, b)  # same seed: the same sequence of runs, bit for bit
    spread = a.std(axis=0).mean()
    assert 2e-4 < spread < 1e-2, spread  # a repeat after a reset is not the same run
    c = _repeats(replace(cfg, seed=5))
    assert not np.array_equal(a, c)
    assert c.std(axis=0).mean() != pytest.approx(spread, rel=1e-6)  # the spread depends on it
    ideal = _repeats(replace(QUIET, noise_std=2e-4))
    assert np.array_equal(ideal[0], ideal[1])  # the ideal plant repeats exactly


# --- issue 23: the plant fixes --------------------------------------------------------------


def test_gravity_feedforward_reads_the_link_angle_not_the_command():
    """The SDK's gravity compensation runs from the joint state: a command far from the link
    must not change the servo's gravity torque (on `command` it does)."""
    for source, follows_link in (("link", True), ("command", False)):
        cfg = plant_config("baxter", gravity_comp_input=source, reset_motion=False)
        with SeaArm(cfg) as sim:
            sim.reset(sim.arm.home)
            q_c = sim.arm.home.copy()
            q_c[E1] += 0.4  # the link lags far behind this for the first ticks
            for _ in range(4):  # the command has reached the servo, the link still lags
                sim.tick(q_c)
            q_link, _ = sim.true_state
            g_now = sim._s[ph.GCUR]  # the gravity feedforward the servo applies
            at_link = sim._g_hat(q_link)
            at_cmd = sim._g_hat(q_c)
            gap = np.max(np.abs(at_link - at_cmd))
            assert gap > 0.05  # the two differ measurably on this pose
            near = at_link if follows_link else at_cmd
            assert np.max(np.abs(g_now - near)) < 0.2 * gap, source


def test_each_robot_id_draws_its_own_noise_by_default():
    a, b = plant_config("baxter"), plant_config("baxter", robot_id="baxter-2")
    assert a.generator_seed != b.generator_seed
    assert plant_config("baxter", robot_id="baxter-2", seed=7).generator_seed == 7
    assert a.parameters()["seed"] == a.generator_seed  # reported as drawn
    with SeaArm(a) as s1, SeaArm(b) as s2:
        q_c = np.tile(s1.arm.home, (50, 1))
        assert not np.array_equal(s1.run(q_c)[0], s2.run(q_c)[0])


def test_baxter_reset_moves_to_the_start_and_keeps_its_transient():
    """Like move_to_joint_positions: the run starts once within 0.5 deg of q0, with the
    integral where the move left it, so holding q0 afterwards still moves the arm (the start
    transient); the ideal plant starts at rest."""
    with SeaArm(plant_config("baxter", noise_std=0.0, velocity_noise_std=0.0)) as sim:
        far = sim.arm.home.copy()
        far[1] += 0.5
        sim.run(np.tile(far, (300, 1)))
        q0, _ = sim.reset(sim.arm.home)
        assert sim.tick_count == 0
        assert np.max(np.abs(q0 - sim.arm.home)) < 0.0095
        integral_at_start = sim.internal_state["integral"].copy()
        Q, _ = sim.run(np.tile(sim.arm.home, (600, 1)))
        assert np.max(np.abs(sim.internal_state["integral"] - integral_at_start)) > 0.05
        assert np.max(np.abs(Q - Q[0])) > 5e-4  # still settling: not at rest
