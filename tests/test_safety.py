"""Unit tests of the emulator's safety filter (pure, no physics)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.messages import FLAG_CLAMPED, FLAG_RATE_LIMITED, FLAG_STALE_DROPPED, FLAG_WATCHDOG_HOLD
from shared.robot_description import load_arm
from shared.safety import CommandFilter, CommandRejected

ARM = load_arm()
RATE = 100.0


@pytest.fixture
def filt() -> CommandFilter:
    f = CommandFilter(ARM.lower, ARM.upper, ARM.velocity_limit, RATE, watchdog_timeout_s=0.2)
    f.reset(ARM.home)
    return f


def test_small_command_passes_unchanged(filt):
    target = ARM.home + 0.001
    assert filt.submit(target, seq=1)
    out = filt.step()
    assert out.flags == 0 and out.command_seq == 1
    np.testing.assert_allclose(out.position, target)


def test_out_of_limit_is_clamped_and_flagged(filt):
    target = ARM.upper + 1.0
    filt.submit(target, seq=1)
    for _ in range(1000):  # long enough for every joint to travel its whole range
        out = filt.step()
        assert out.flags & FLAG_CLAMPED
        assert np.all(out.position <= ARM.upper) and np.all(out.position >= ARM.lower)
    np.testing.assert_allclose(out.position, ARM.upper)


def test_jump_is_rate_limited_then_reached(filt):
    target = ARM.home.copy()
    target[0] += 0.5  # S0: 1.5 rad/s -> 0.015 rad per tick, so 34 ticks
    filt.submit(target, seq=1)
    previous = ARM.home.copy()
    ticks = 0
    while True:
        out = filt.step()
        step = np.abs(out.position - previous)
        assert np.all(step <= ARM.velocity_limit / RATE + 1e-12)
        previous = out.position
        ticks += 1
        if not out.flags & FLAG_RATE_LIMITED:
            break
    assert ticks == int(np.ceil(0.5 / (ARM.velocity_limit[0] / RATE)))
    np.testing.assert_allclose(out.position, target, atol=1e-12)


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.zeros(6), "7 joint values"),
        (np.zeros((2, 7)), "7 joint values"),
        (np.array([0, 0, np.nan, 0, 0, 0, 0]), r"NaN/inf at joint indices \[2\]"),
        (np.array([np.inf, 0, 0, 0, 0, 0, -np.inf]), r"\[0, 6\]"),
        (["a"] * 7, "not numeric"),
    ],
)
def test_malformed_commands_are_rejected_and_change_nothing(filt, bad, match):
    filt.submit(ARM.home, seq=1)
    before = filt.step()
    with pytest.raises(CommandRejected, match=match):
        filt.submit(bad, seq=2)
    after = filt.step()
    np.testing.assert_array_equal(before.position, after.position)
    assert filt.last_seq == 1  # the rejected command did not consume a sequence number


def test_stale_and_repeated_seq_are_dropped(filt):
    target = ARM.home + 0.01
    assert filt.submit(target, seq=5)
    assert not filt.submit(ARM.home - 0.01, seq=3)  # older
    assert not filt.submit(ARM.home - 0.01, seq=5)  # repeated
    out = filt.step()
    assert out.flags & FLAG_STALE_DROPPED and out.command_seq == 5
    np.testing.assert_allclose(out.position, target)
    assert not filt.step().flags & FLAG_STALE_DROPPED  # reported once
    assert filt.submit(target, seq=6)


def test_watchdog_holds_last_setpoint_in_realtime_mode(filt):
    target = ARM.home.copy()
    target[3] += 1.0  # needs ~67 ticks
    filt.submit(target, seq=10, now=0.0)
    for i in range(20):
        out = filt.step(now=0.01 * (i + 1))
        assert not out.flags & FLAG_WATCHDOG_HOLD
    held = filt.step(now=0.25)
    assert held.flags & FLAG_WATCHDOG_HOLD
    np.testing.assert_array_equal(held.position, out.position)  # stopped where it was
    assert np.all(filt.step(now=1.0).position == out.position)
    # After a hold a new client may restart its sequence numbers.
    assert filt.submit(ARM.home, seq=1, now=1.0)
    assert not filt.step(now=1.01).flags & FLAG_WATCHDOG_HOLD


def test_no_command_yet_means_hold_in_realtime_but_not_in_lockstep(filt):
    assert filt.step(now=5.0).flags & FLAG_WATCHDOG_HOLD
    assert not filt.step().flags & FLAG_WATCHDOG_HOLD  # lockstep has no wall clock


def test_random_commands_always_within_limits_and_rate(filt):
    rng = np.random.default_rng(0)
    previous = filt.applied.copy()
    for seq in range(2000):
        wild = rng.normal(0, 4, ARM.dof)
        filt.submit(wild, seq=seq)
        out = filt.step()
        assert np.all(out.position >= ARM.lower) and np.all(out.position <= ARM.upper)
        assert np.all(np.abs(out.position - previous) <= ARM.velocity_limit / RATE + 1e-12)
        previous = out.position


def test_result_is_a_copy(filt):
    out = filt.step()
    out.position[:] = 99.0
    assert np.all(filt.applied < 99.0)


def test_constructor_validates():
    with pytest.raises(ValueError, match="lower <= upper"):
        CommandFilter(ARM.upper, ARM.lower, ARM.velocity_limit)
    with pytest.raises(ValueError, match="one value per joint"):
        CommandFilter(ARM.lower, ARM.upper, ARM.velocity_limit[:3])


def test_sequence_restarts_once_per_hold_and_old_stream_packets_stay_dropped(filt):
    """The watchdog hold lets a new client start from any seq, however long the hold lasts;
    its first accepted command ends the hold and the sequence check applies again."""
    assert filt.submit(ARM.home + 0.01, seq=500, now=0.0)
    filt.step(now=0.01)
    for i in range(1, 6):  # a long hold: many ticks without commands
        assert filt.step(now=0.3 + 0.01 * i).flags & FLAG_WATCHDOG_HOLD
    assert filt.last_seq is None
    assert filt.submit(ARM.home, seq=0, now=0.36)  # the new client, from seq 0
    assert filt.last_seq == 0 and not filt.holding
    assert not filt.submit(ARM.home + 0.2, seq=0, now=0.362)  # duplicate of the new one
    out = filt.step(now=0.37)
    assert out.flags & FLAG_STALE_DROPPED and not out.flags & FLAG_WATCHDOG_HOLD
    assert out.command_seq == 0
    assert filt.submit(ARM.home, seq=1, now=0.38)
    _, flags, seq = filt.step(now=0.39)  # Applied also unpacks as a tuple
    assert seq == 1 and not flags & FLAG_STALE_DROPPED


@pytest.mark.parametrize("huge", [2**63, 2**63 - 1, 10**12])
def test_one_far_seq_never_makes_later_commands_stale(filt, huge):
    """Issue 25: one step with seq 2^63 made every later step of that client stale."""
    assert filt.submit(ARM.home, seq=1) and filt.submit(ARM.home, seq=2)
    with pytest.raises(CommandRejected, match=f"seq {huge} "):
        filt.submit(ARM.home, seq=huge)
    assert filt.last_seq == 2
    assert filt.submit(ARM.home + 0.01, seq=3)  # the stream goes on
    assert filt.step().command_seq == 3
    with pytest.raises(CommandRejected, match="outside"):
        filt.submit(ARM.home, seq=-1)
