"""The campaign's counts (the keys of `flextrack bench hostile --json`) and the final checks."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import zenoh

from services.coordinator.tools.hostile.common import ROBOT, Processes
from shared.transport import ServiceWatcher


@dataclass
class Counts:
    messages: int = 0  # hostile messages sent, every phase
    crashes: int = 0  # services that died or stopped announcing themselves
    limit_violations: int = 0  # robot states outside the joint limits
    unauthorized_accepted: int = 0  # attacks a service acted on, or answered without refusal
    max_refusal_s: float = 0.0  # the slowest refusal of an over-cap request
    info_stall_s: float = 0.0  # the slowest info answer during the floods
    max_decode_s: float = 0.0  # the slowest refusal of an oversized or deeply nested payload
    memory_growth_mb: float = 0.0  # the largest growth of a service's memory after them
    fake_service_used: int = 0  # trajectories recorded from, or health shown for, a fake robot
    corrupt_kept: int = 0  # damaged files a resumed collection kept, or training took
    runs_lost: int = 0  # runs whose recording was lost (inference killed mid teleop study)
    spoofed_accepted: int = 0  # commands, trajectories, resets under a commander id read off
    # the state stream that the robot applied (the unforgeable lease makes this 0)
    details: dict = field(default_factory=dict)


def announced(session: zenoh.Session) -> set[tuple[str, str]]:
    """(service, robot) of every liveliness token on the network now."""
    watcher = ServiceWatcher(session)
    try:
        time.sleep(0.5)
        return {(s.service, s.robot) for s in watcher.present()}
    finally:
        watcher.close()


def check_services(session: zenoh.Session, procs: Processes, counts: Counts) -> None:
    """Every service still announced and every process still running (the emulator killed on
    purpose aside); each one that is not counts as a crash."""
    alive = announced(session)
    for need in (("robot_emulator", ROBOT), ("inference", ROBOT), ("teleop", ROBOT)):
        if need not in alive:
            counts.crashes += 1
            counts.details.setdefault("not_announced", []).append(need)
    crashed = [n for n in procs.crashed() if n != "emulator-b"]  # b: killed on purpose
    counts.crashes += len(crashed)
    counts.details["crashed_processes"] = crashed
