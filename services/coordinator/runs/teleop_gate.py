"""When a teleop run records, and when it is over: its timing constants and its two gates.

`LiveGate` (pure): the first q_d source seen is the run's; a live run ends when the person's
input is gone. `check_commander`: a robot commanded by another client (`CommandRefused`), or
one that faulted (`RobotFaulted`, with the robot's reason), ends a run in one line.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from services.coordinator.clients.robot import CommandRefused
from shared.messages import DesiredSetpoint
from shared.robot import RobotFaulted

# Jitter buffer: ticks of reference delay beyond the BRNN's lookahead, so a stall of the
# inference stream shorter than this costs no fallback. Chosen by measurement: see
# `flextrack bench realtime` (fallback_share_by_slack) and docs/protocol.md: the smallest D
# with no fallback in the first four 60 s phases measured on 2026-12-15 (3 still let 1-3
# ticks a minute fall back). 18 later phases needed D = 1-4 outside the VM's 45-130 ms host
# freezes; no D short of ~14 absorbs those, so D stayed 5.
DEFAULT_SLACK = 5
# SCHED_FIFO the bench asks for (shared/realtime.py; `flextrack --rt-priority` elsewhere): on a
# loaded host the relay otherwise waits for a core (measured, issue 11: q_d up to 216 ms late)
RT_PRIORITY = 20
QD_TIMEOUT_S = 1.0  # no q_d for this long: the teleop service is gone, unless still announced
QD_GONE_S = 10.0  # ... then this long (a starved host stalls a live teleop for seconds:
# measured 1 s gaps at load 14 on 2 cores, which ended live runs that were still driving)
INPUT_GONE_TICKS = 100  # live: this many q_d ticks in a row with the input lost, after
# driving, mean the person's input is gone (ticks, not wall time: a stalled host pauses both)
REFUSED_TICKS = 50  # ticks the robot may name another commander before we give up


@dataclass
class LiveGate:
    """Which q_d a run records and when a live run is over; pure.

    The first source seen is the run's q_d source; setpoints from any other source are
    ignored (reported once each). Live runs end when the input is gone: INPUT_GONE_TICKS
    setpoints in a row with status `input_lost` after the teleop had real input."""

    live: bool
    log: Callable[[str], None] = print
    source: str = ""
    ignored: set[str] = field(default_factory=set)
    driven: bool = False  # the teleop has had input in this run
    lost_ticks: int = 0  # setpoints in a row with the input lost

    def accept(self, msg: DesiredSetpoint) -> bool:
        if not self.source:
            self.source = msg.source or "?"
            self.log(f"teleop: q_d from teleop service {self.source}")
        if (msg.source or "?") == self.source:
            return True
        if msg.source not in self.ignored:
            self.ignored.add(msg.source)
            self.log(f"teleop: ignoring q_d from a second source {msg.source!r}")
        return False

    def input_gone(self, msg: DesiredSetpoint) -> bool:
        if not self.live:
            return False
        if msg.status != "input_lost":
            self.driven, self.lost_ticks = True, 0
            return False
        self.lost_ticks += 1
        # nobody has driven yet: keep waiting for the person to start
        return self.driven and self.lost_ticks >= INPUT_GONE_TICKS


def check_commander(commander: str, robot, ticks: int, faulted: bool = False) -> None:
    """One line, not a silent dead recording, when the robot obeys someone else or has
    faulted (its states flag FLAG_FAULT; robot/info says why)."""
    if faulted:
        try:
            why = robot.info(refresh=True).parameters.get("fault", "") or "see robot/info"
        except Exception as exc:  # the line must come out whatever the robot answers
            why = f"robot/info: {exc}"
        raise RobotFaulted(robot.robot, why)
    if ticks >= REFUSED_TICKS and commander and commander != robot.client:
        raise CommandRefused(
            f"robot {robot.robot!r} is commanded by {commander}: our commands are refused "
            "(one commander at a time); stop that client, or record with it"
        )
