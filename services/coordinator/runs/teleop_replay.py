"""The teleop study's replays: the compensated run's q_d stream played again at 100 Hz.

The baseline replay plays the very same q_d with q_f = q_d on the same delayed reference
(lookahead + slack ticks), so every run is measured against one reference; a replay with a
precomputed q_f (the linear FIR on the whole recorded stream) plays that q_f instead. In
robot mode, after a stall the replay sends the samples it owes at once (the robot buffers
them by index), so the robot never waits for samples that are already overdue.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from services.coordinator.clients.live import Live
from services.coordinator.clients.teleop import robot_mode
from services.coordinator.clients.teleop_relay import RobotStates
from services.coordinator.runs.teleop_gate import DEFAULT_SLACK, check_commander
from services.coordinator.science.realtime import (
    FAULTED,
    CompensatedTracker,
    RealtimeRecord,
    RealtimeRun,
)
from services.coordinator.science.teleop import record_from_states
from shared.periodic import run_periodic
from shared.realtime import settle_heap
from shared.robot import RobotFaulted
from shared.robot_endpoint import RATE_HZ


def run_baseline_replay(
    env: Live,
    desired_stream: np.ndarray,
    gain: float,
    lookahead: int,
    slack: int = DEFAULT_SLACK,
    feedforward: np.ndarray | None = None,
    stream_index: np.ndarray | None = None,
) -> RealtimeRun:
    """The same q_d stream at 100 Hz with q_f = q_d, the law where the compensated run had
    it, on the same delayed reference (lookahead + `slack` ticks), paced by the drift-free
    loop. Ctrl-C stops it early and keeps what was replayed (`ended` says so). With
    `feedforward` (row n for q_d row n, computed beforehand) the replay plays that q_f
    instead. Ticks the robot had no q_d for (it held) are the record's fallback ticks.
    `stream_index` (the compensated run's) names each row's q_d sample in the record."""
    robot = robot_mode(env)
    delay = lookahead + slack
    joints = len(env.robot.info().joint_names)
    states = RobotStates(env.node.session, env.robot.robot, joints)
    tracker = CompensatedTracker(gain, delay, use_feedforward=feedforward is not None)
    if robot:
        work = _send_ahead(env, states, desired_stream, feedforward, gain, delay)
    else:
        work = _command_each_tick(env, states, tracker, desired_stream, feedforward)
    ended, fault = "replayed", ""
    settle_heap()
    try:
        if len(desired_stream):
            run_periodic(work, 1.0 / RATE_HZ, lambda: False)
        # the last sample's own period, then (robot mode) the robot's playout delay
        time.sleep(((delay if robot else slack) + 4) / RATE_HZ)
    except KeyboardInterrupt:
        ended = "Ctrl-C"
    except RobotFaulted as exc:  # the robot holds the arm: the replay ends, its ticks kept
        ended, fault = FAULTED, str(exc)
    finally:
        states.close()
    record = _replay_record(robot, states, tracker, desired_stream, feedforward, stream_index)
    return RealtimeRun(
        record, desired_stream, np.array([]), mode="robot" if robot else "coordinator",
        delay_ticks=delay, ended=ended, fault=fault,
    )  # fmt: skip


def _send_ahead(
    env: Live,
    states: RobotStates,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
    gain: float,
    delay: int,
) -> Callable[[int, float], bool]:
    """The replay's tick in robot mode: at loop tick k every sample up to index k is sent.

    The robot plays index i at a fixed tick, `delay` ticks after the stream's first command
    (shared/feedforward_mode.py), and drops a sample that comes after it. Sending one sample
    per tick and never catching up (as the replay did) left every sample after a stall of
    the coordinator longer than that behind: the robot held the arm to the end of the
    replay (the walkthrough's "baseline did not move"). Here the samples a stall delayed go
    out at once: the robot buffers them by index and plays each at its own tick, so this
    burst is never applied as one, and every later sample is on time again."""
    sent = 0
    env.robot.commander_id()  # the lease, claimed before the clock starts

    def work(k: int, _now: float) -> bool:
        nonlocal sent
        while sent <= min(k, len(desired) - 1):
            i, sent = sent, sent + 1
            q_f = desired[i] if feedforward is None else feedforward[i]
            env.robot.send_feedforward(i, desired[i], q_f, gain, delay)
        check_commander(states.commander, env.robot, sent, states.fault)
        return sent >= len(desired)

    return work


def _command_each_tick(
    env: Live,
    states: RobotStates,
    tracker: CompensatedTracker,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
) -> Callable[[int, float], bool]:
    """The replay's tick in coordinator mode (an endpoint without the feedforward mode):
    the law here, one sample per tick. A position command is applied when it arrives, so a
    stall costs time, never a burst."""
    played = iter(range(len(desired)))

    def work(_k: int, _now: float) -> bool:
        i = next(played)
        tracker.add_desired(desired[i])
        a = tracker.reference_index()
        if feedforward is not None and a >= 0:
            tracker.add_feedforward(a, feedforward[a])
        measured = states.position if states.position is not None else desired[i]
        q_c = tracker.command(measured)
        env.robot.send_command(desired[0] if q_c is None else q_c)
        check_commander(states.commander, env.robot, i, states.fault)
        return i + 1 >= len(desired)

    return work


def _replay_record(
    robot: bool,
    states: RobotStates,
    tracker: CompensatedTracker,
    desired: np.ndarray,
    feedforward: np.ndarray | None,
    stream_index: np.ndarray | None,
) -> RealtimeRecord:
    if robot:
        use_ff = feedforward is not None
        ff = dict(enumerate(feedforward)) if use_ff else {}
        sample_of = int if stream_index is None else (lambda i: int(stream_index[i]))
        return record_from_states(states.log, dict(enumerate(desired)), ff, use_ff, sample_of)[0]
    if len(desired):
        tracker.finish(states.position if states.position is not None else desired[-1])
    return tracker.record
