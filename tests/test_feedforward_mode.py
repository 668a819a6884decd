"""Feedforward command mode (shared/feedforward_mode.py): the law at the robot's tick, the
by-index playout buffer, late and missing samples, and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from services.coordinator.science.control import track
from shared.feedforward_mode import (
    MAX_FILTER_WINDOW,
    FeedforwardPlayout,
    FeedforwardRejected,
    LinearFilter,
    feedback_command,
)
from shared.messages import (
    FLAG_FEEDFORWARD_LATE,
    FLAG_FEEDFORWARD_LINEAR,
    FLAG_STOPPED,
    FeedforwardCommand,
    FeedforwardFilter,
)

J = 3
K = 0.4
TELEOP = "kbd-1"  # the teleop instance whose q_d a stream plays


def _cmd(n: int, q_d: np.ndarray, q_f: np.ndarray | None = None, delay: int = 0, gain=K, source=""):
    return FeedforwardCommand(
        seq=n, stamp=0.0, index=n, desired=q_d, feedforward=q_f, gain=gain, delay=delay,
        source=source,
    )  # fmt: skip


def _trajectory(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n)[:, None] / 100.0
    q_d = np.sin(2 * np.pi * 0.7 * t + np.arange(J))
    q_f = q_d + 0.1 * np.cos(2 * np.pi * 0.7 * t)
    return q_d, q_f


def _plant(q: np.ndarray, q_c: np.ndarray) -> np.ndarray:
    return q + 0.5 * (q_c - q)  # a first-order servo: the response lags the setpoint


def test_playout_applies_the_same_law_as_offline_tracking() -> None:
    """Streamed through the buffer, every tick's q_c equals control.track's on the same plant."""
    q_d, q_f = _trajectory()
    state = {"q": q_d[0].copy()}

    def step(q_c: np.ndarray) -> np.ndarray:
        state["q"] = _plant(state["q"], q_c)
        return state["q"]

    offline = track(step, q_d, q_f, gain=K)
    playout = FeedforwardPlayout(J)
    q = q_d[0].copy()
    commands = []
    for n in range(len(q_d)):
        playout.submit(_cmd(n, q_d[n], q_f[n]))
        tick = playout.next_command(q, n / 100.0)
        assert tick.index == n and tick.flags == 0
        commands.append(tick.target)
        if n > 0:  # row 0 of `track` is the rest pose the plant starts at: never stepped
            q = _plant(q, tick.target)
    # from row 1 on both ran q_f(n) - k (q - q_d(n - 1)) against the same plant
    np.testing.assert_allclose(np.array(commands)[1:], offline.command[1:], atol=1e-12)
    assert playout.stats.played == len(q_d)


def test_jitter_shorter_than_the_delay_costs_nothing_and_longer_falls_back() -> None:
    """q_d(n) arrives at tick n, q_f(n) lookahead + jitter ticks later; with delay
    lookahead + D, a jitter <= D is absorbed and a longer one is a flagged baseline tick."""
    q_d, q_f = _trajectory(80)
    lookahead, slack = 5, 3
    jitter = {20: 2, 21: 3, 40: 4, 41: 6}  # ticks late, per index
    arrivals: dict[int, list[FeedforwardCommand]] = {}
    for n in range(len(q_d)):
        arrivals.setdefault(n, []).append(_cmd(n, q_d[n], delay=lookahead + slack))
        t = n + lookahead + jitter.get(n, 0)
        arrivals.setdefault(t, []).append(_cmd(n, q_d[n], q_f[n], delay=lookahead + slack))
    playout = FeedforwardPlayout(J)
    played = {}
    q = q_d[0].copy()
    for tick in range(len(q_d) + lookahead + slack):
        for c in arrivals.get(tick, []):
            playout.submit(c)
        out = playout.next_command(q, tick / 100.0)
        if out.index >= 0:
            assert tick == out.index + lookahead + slack  # applied exactly `delay` ticks after q_d
            played[out.index] = out
            q = out.target
    late = sorted(n for n, o in played.items() if o.flags & FLAG_FEEDFORWARD_LATE)
    assert late == [40, 41]
    assert playout.stats.late == 2 and playout.stats.stale == 2  # their q_f came after the tick
    # a late tick is the baseline law: q_f = q_d(n)
    previous = {n: played[n - 1].target for n in (40, 41)}
    for n in (40, 41):
        expected = feedback_command(q_d[n], previous[n], q_d[n - 1], K)
        np.testing.assert_allclose(played[n].target, expected)


def test_missing_reference_holds_and_stale_or_far_commands_are_dropped() -> None:
    q_d, q_f = _trajectory(10)
    playout = FeedforwardPlayout(J, capacity=20)
    q = q_d[0]
    for n in (0, 1, 3):  # q_d(2) never arrives
        playout.submit(_cmd(n, q_d[n], q_f[n]))
    outs = [playout.next_command(q, k / 100.0) for k in range(4)]
    assert [o.index for o in outs] == [0, 1, 2, 3]
    assert outs[2].target is None and outs[2].flags == FLAG_FEEDFORWARD_LATE
    assert outs[3].target is not None and outs[3].flags == 0
    assert not playout.submit(_cmd(1, q_d[1], q_f[1]))  # already played
    assert not playout.submit(_cmd(3 + 30, q_d[3], q_f[3]))  # beyond the buffer's capacity
    assert playout.stats.stale == 2 and playout.stats.held == 1
    playout.reset()
    assert not playout.active
    assert playout.submit(_cmd(0, q_d[0]))  # a new stream may start anywhere


def test_a_missed_tick_skips_its_index_instead_of_delaying_the_rest() -> None:
    q_d, q_f = _trajectory(10)
    playout = FeedforwardPlayout(J)
    for n in range(10):
        playout.submit(_cmd(n, q_d[n], q_f[n], delay=1))
    times = [0.0, 0.0102, 0.0195, 0.0501, 0.06]  # jitter < half a period; then 2 ticks missed
    assert [playout.next_command(q_d[0], t).index for t in times] == [-1, 0, 1, 4, 5]


@pytest.mark.parametrize(
    "bad",
    [
        {"desired": np.zeros(J + 1)},
        {"feedforward": np.full(J, np.nan)},
        {"gain": 1.5},
        {"gain": -0.1},
        {"delay": -1},
        {"delay": 10_000},
        {"index": -3},
    ],
)
def test_malformed_commands_are_refused_and_change_nothing(bad: dict) -> None:
    playout = FeedforwardPlayout(J)
    fields = {"index": 0, "desired": np.zeros(J), "feedforward": None, "gain": K, "delay": 2}
    cmd = FeedforwardCommand(seq=1, stamp=0.0, **{**fields, **bad})
    with pytest.raises(FeedforwardRejected):
        playout.submit(cmd)
    assert not playout.active


def _fir(window: int = 5, anchor: int = 2, seed: int = 0, client: str = "") -> LinearFilter:
    """A seeded FeedforwardFilter (J joints), validated as an endpoint does."""
    rng = np.random.default_rng(seed)
    msg = FeedforwardFilter(
        seq=1, stamp=0.0, taps=rng.normal(size=(J, window, J)) * 0.1, bias=rng.normal(size=J),
        in_mean=rng.normal(size=J), anchor=anchor, client=client,
    )  # fmt: skip
    linear = LinearFilter.from_message(msg, J)
    assert linear is not None
    return linear


def _expected_fir(linear: LinearFilter, q_d: np.ndarray, n: int) -> np.ndarray:
    """The filter by its definition, the window edge-padded inside q_d[: known]."""
    rows = [q_d[int(np.clip(n + t - linear.anchor, 0, len(q_d) - 1))] for t in range(linear.window)]
    return linear.bias + np.einsum("otj,tj->o", linear.taps, np.array(rows) - linear.in_mean)


def test_late_learned_q_f_switches_to_the_linear_filter_and_back_within_one_tick() -> None:
    """The learned stream stops at index 20 and comes back at 30: ticks 20-29 play the
    robot's linear filter on the q_d it holds (flagged late + linear), 19 and 30 the learned
    q_f; the law around either q_f is the same."""
    q_d, q_f = _trajectory()
    linear = _fir()
    playout = FeedforwardPlayout(J)
    playout.set_filter(linear)
    delay = 4  # tick k plays k - 4 and holds q_d up to k: the filter looks 2 ahead
    q = q_d[0].copy()
    levels = []
    for k in range(len(q_d)):
        playout.submit(_cmd(k, q_d[k], None if 20 <= k < 30 else q_f[k], delay))
        tick = playout.next_command(q, k / 100.0)
        n = tick.index
        if n < 0:
            continue
        late = bool(tick.flags & FLAG_FEEDFORWARD_LATE)
        by_fir = bool(tick.flags & FLAG_FEEDFORWARD_LINEAR)
        levels.append((n, "linear" if by_fir else "none" if late else "learned"))
        expected_f = _expected_fir(linear, q_d, n) if 20 <= n < 30 else q_f[n]
        previous = q_d[max(n - 1, 0)]
        np.testing.assert_allclose(tick.target, feedback_command(expected_f, q, previous, K))
        q = _plant(q, tick.target)
    by_index = dict(levels)
    assert by_index[19] == "learned" and by_index[30] == "learned"
    assert all(by_index[n] == "linear" for n in range(20, 30))
    assert playout.stats.levels() == {"learned": len(levels) - 10, "linear": 10, "none": 0}
    assert playout.stats.as_dict()["feedforward_linear"] == 10


def test_without_a_filter_or_for_another_client_a_late_tick_plays_q_d() -> None:
    q_d, q_f = _trajectory(10)
    for linear in (None, _fir(client="someone-else")):
        playout = FeedforwardPlayout(J)
        playout.set_filter(linear)
        for n in range(10):
            cmd = _cmd(n, q_d[n], None if n == 5 else q_f[n])
            cmd.client = "me"
            playout.submit(cmd)
        q = q_d[0].copy()
        for n in range(10):
            tick = playout.next_command(q, n / 100.0)
            if n == 5:
                assert tick.flags == FLAG_FEEDFORWARD_LATE
                np.testing.assert_allclose(tick.target, feedback_command(q_d[5], q, q_d[4], K))
        assert playout.stats.levels() == {"learned": 9, "linear": 0, "none": 1}


def test_the_filter_window_repeats_the_edge_where_the_robot_holds_no_sample() -> None:
    """At a stream's start (no past) and at its buffered end (no future), like the FIR's
    edge-padded training windows."""
    q_d, _ = _trajectory(6)
    linear = _fir(window=7, anchor=3)
    playout = FeedforwardPlayout(J)
    playout.set_filter(linear)
    for n in range(6):
        playout.submit(_cmd(n, q_d[n]))
    q = q_d[0].copy()
    for n in range(6):
        tick = playout.next_command(q, n / 100.0)
        expected = feedback_command(_expected_fir(linear, q_d, n), q, q_d[max(n - 1, 0)], K)
        np.testing.assert_allclose(tick.target, expected)


@pytest.mark.parametrize(
    ("change", "why"),
    [
        ({"kind": "fir+memory"}, "kind"),
        ({"taps": np.zeros((J, 4, J + 1))}, "taps must be"),
        ({"taps": np.zeros((J, MAX_FILTER_WINDOW + 1, J))}, "taps must be"),
        ({"taps": np.full((J, 4, J), np.nan)}, "finite"),
        ({"taps": np.full((J, 4, J), 1e9)}, "finite and within"),
        ({"bias": np.zeros(J + 1)}, "bias"),
        ({"in_mean": np.full(J, np.inf)}, "in_mean"),
        ({"anchor": 4}, "anchor"),
        ({"anchor": -1}, "anchor"),
        ({"memory_taps": np.zeros((J, 2, J))}, "come together"),
        ({"memory_taps": np.zeros((J, 2, J)), "memory_s": np.array([0.5])}, "memory_taps must"),
        ({"memory_taps": np.zeros((J, 1, J)), "memory_s": np.array([-1.0])}, "memory_s must"),
        ({"memory_taps": np.zeros((J, 1, J)), "memory_s": np.array([1.0]), "rate_hz": 0.0}, "rate"),
    ],
)
def test_a_malformed_filter_is_refused_in_one_line(change: dict, why: str) -> None:
    good = {"taps": np.zeros((J, 4, J)), "bias": np.zeros(J), "in_mean": np.zeros(J), "anchor": 1}
    msg = FeedforwardFilter(seq=1, stamp=0.0, **(good | change))
    with pytest.raises(FeedforwardRejected, match=why):
        LinearFilter.from_message(msg, J)


def test_a_filter_message_without_taps_clears_it() -> None:
    assert LinearFilter.from_message(FeedforwardFilter(seq=1, stamp=0.0), J) is None


def test_a_stop_overtakes_the_buffered_reference_and_resume_plays_it_again() -> None:
    """Stop: from the next tick the pose measured then is held (FLAG_STOPPED), whatever the
    buffer holds, while the buffer is consumed at its clock; resume: the hold ends when the
    sample sent with the resume is due, `delay` ticks later, and the law runs again."""
    delay = 5
    q_d, q_f = _trajectory(40)
    playout = FeedforwardPlayout(J)
    assert not playout.stop(TELEOP)  # no stream: nothing to stop
    q = q_d[0].copy()
    flags, targets, held_at = [], [], None
    for n in range(len(q_d)):
        playout.submit(_cmd(n, q_d[n], q_f[n], delay=delay, source=TELEOP))
        if n == 12:
            assert not playout.stop("another-teleop")  # not the q_d this stream plays
            assert playout.stop(TELEOP)
            held_at = q.copy()
        if n == 20:
            playout.resume("another-teleop")  # nothing
            playout.resume(TELEOP)
        tick = playout.next_command(q, n / 100.0)
        flags.append(tick.flags)
        targets.append(tick.target)
        if tick.target is not None:
            q = _plant(q, tick.target)
    stopped = [i for i, f in enumerate(flags) if f & FLAG_STOPPED]
    assert stopped == list(range(12, 20 + delay))  # at once; until the resume's sample is due
    for i in stopped:
        np.testing.assert_array_equal(targets[i], held_at)
    assert playout.stats.stops == 1 and playout.stats.stopped == len(stopped)
    after = 20 + delay
    assert flags[after] == 0 and not playout.stopped
    # the law again, on the index due at that tick: q_f(n) - k (q - q_d(n - 1))
    assert targets[after] is not None and not np.allclose(targets[after], held_at)


def test_a_repeated_stop_keeps_the_held_pose_and_a_resume_without_stop_changes_nothing() -> None:
    playout = FeedforwardPlayout(J)
    q_d, q_f = _trajectory(30)
    playout.resume(TELEOP)  # nothing held: no effect
    playout.submit(_cmd(0, q_d[0], q_f[0], source=TELEOP))
    first = playout.next_command(q_d[0], 0.0)
    assert first.flags == 0
    playout.stop(TELEOP)
    playout.submit(_cmd(1, q_d[1], q_f[1]))
    a = playout.next_command(q_d[1], 0.01)
    playout.stop(TELEOP)  # the teleop repeats its order: same pose
    playout.submit(_cmd(2, q_d[2], q_f[2]))
    b = playout.next_command(q_d[5], 0.02)
    assert a.flags & FLAG_STOPPED and b.flags & FLAG_STOPPED
    np.testing.assert_array_equal(a.target, b.target)
    np.testing.assert_array_equal(a.target, q_d[1])
    playout.reset()  # a new stream is not held, and one with no source obeys no stop
    assert not playout.stopped
    playout.submit(_cmd(0, q_d[0], q_f[0]))
    assert not playout.stop("") and not playout.stop(TELEOP)
