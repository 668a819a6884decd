"""Scoring the teleop study (Table IV, Fig. 9): its real-time runs, aligned and measured.

The runs (runs/teleop.py) are RealtimeRuns of one q_d stream; what the robot played comes
from its own JointStates (`record_from_states`); every run is compared at the q_d samples
all of them played (`aligned`, by the teleop's tick), so row i of each is one and the same
q_d sample, then scored like a lockstep study (`teleop_study`). Free of Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.coordinator.science.control import TrackResult
from services.coordinator.science.experiments import MethodRun, StudyResult
from services.coordinator.science.methods import COMPENSATED, REGISTRY, REPLAY, realtime_methods
from services.coordinator.science.metrics import noise_floor, tracking_error
from services.coordinator.science.realtime import RealtimeRecord, RealtimeRun, host_attribution
from shared.messages import FLAG_FEEDFORWARD_LATE, FLAG_FEEDFORWARD_LINEAR, FLAG_STOPPED, JointState
from shared.robot_description import load_arm

FLOOR_REPEAT = "baseline_repeat"  # the second baseline replay: a noise floor, not a method


def floor_method() -> str:
    """The replay the study plays twice (`RealtimePlay.floor`): its second is FLOOR_REPEAT."""
    return next(m.name for m in realtime_methods(REPLAY) if m.realtime.floor)


def _applied(
    states: list[tuple[float, JointState]], desired: dict[int, np.ndarray]
) -> dict[int, JointState]:
    """The first state that applied each index n (its command_seq) of `desired`."""
    applied: dict[int, JointState] = {}
    for _, s in states:
        if s.command_seq in desired and s.command_seq not in applied:
            applied[s.command_seq] = s
    return applied


def record_from_states(
    states: list[tuple[float, JointState]],
    desired: dict[int, np.ndarray],
    feedforward: dict[int, np.ndarray],
    use_feedforward: bool,
    sample_of: Callable[[int], int] = int,
) -> tuple[RealtimeRecord, dict[int, JointState]]:
    """The run as the robot played it: the first state that applied index n (command_seq)
    gives q_c(n) (after safety) and the response q one tick later. Indices whose q_d never
    arrived (the robot held) have no row, so rows follow the received q_d stream; each
    row's `index` is sample_of(n), the q_d sample it played."""
    applied = _applied(states, desired)
    record = RealtimeRecord()
    falling_back = False
    # the robot flags a tick that lacked q_f (baseline law) or q_d too (it held); a baseline
    # run sends q_f = q_d, so there the flag means the robot held the arm
    missing, back = (
        ("no q_f, baseline feedback", "q_f back, compensation resumed")
        if use_feedforward
        else ("no q_d in time, the robot held", "q_d back")
    )
    stopped = False
    for n in sorted(applied):
        s = applied[n]
        held = bool(s.flags & FLAG_STOPPED)  # the operator let go: the robot held its pose
        late = bool(s.flags & FLAG_FEEDFORWARD_LATE) and not held
        if late != falling_back:
            linear = use_feedforward and bool(s.flags & FLAG_FEEDFORWARD_LINEAR)
            why = "no q_f, the robot's linear FIR + feedback" if linear else missing
            record.events.append(f"sample {n}: {why if late else back}")
            falling_back = late
        if held != stopped:
            record.events.append(f"sample {n}: {'stopped: held' if held else 'motion resumed'}")
            stopped = held
        q_f = feedforward.get(n) if use_feedforward and not late else None
        # a held tick's reference is the pose held (what the arm was asked to do)
        q_d = s.applied if held else desired[n]
        record.desired.append(q_d)
        record.feedforward.append(q_d if held or q_f is None else q_f)
        record.command.append(s.applied)
        record.actual.append(s.position)
        record.fallback.append(late)
        record.stopped.append(held)
        record.index.append(sample_of(n))
    return record, applied


def feedforward_levels(applied: dict[int, JointState]) -> dict[str, int]:
    """Ticks per feedforward level from the robot's flags on the states that applied each
    index: learned (no flag), linear (late, the robot's linear filter), none (late: q_f = q_d,
    or the robot held for lack of q_d); held (a stop: the operator let go, no law ran)."""
    levels = {"learned": 0, "linear": 0, "none": 0, "held": 0}
    for s in applied.values():
        if s.flags & FLAG_STOPPED:
            levels["held"] += 1
        elif not s.flags & FLAG_FEEDFORWARD_LATE:
            levels["learned"] += 1
        elif s.flags & FLAG_FEEDFORWARD_LINEAR:
            levels["linear"] += 1
        else:
            levels["none"] += 1
    return levels


def reference_delay_ms(run: RealtimeRun) -> dict:
    """q_d(n) reaching the coordinator -> q_c(n) applied at the robot (robot mode), ms."""
    applied, arrived = run.timing.get("applied_stamp", {}), run.timing.get("desired_at")
    d = [applied[n] - arrived[n] for n in applied if arrived is not None and n in arrived]
    if not d:
        return {}
    a = np.asarray(d) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def aligned(arrays: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """Every run's rows at the q_d samples all of them played (by `index`), so row i of each
    is one and the same q_d sample; runs without indices are left as they are (rows)."""
    if any(len(a["index"]) != len(a["actual"]) or not len(a["index"]) for a in arrays.values()):
        return arrays
    common = set.intersection(*(set(a["index"].tolist()) for a in arrays.values()))
    out = {}
    for name, a in arrays.items():
        keep = np.isin(a["index"], list(common))
        order = np.argsort(a["index"][keep], kind="stable")
        out[name] = {k: v[keep][order] for k, v in a.items()}
    return out


def _is_compensated(name: str) -> bool:
    """The method's run is the teleop study's compensated run (method registry)."""
    method = REGISTRY.get(name)
    return method is not None and method.realtime is not None and (
        method.realtime.run == COMPENSATED
    )  # fmt: skip


def run_notes(name: str, run: RealtimeRun, fallback_ticks: int) -> dict:
    """A run's notes in the table: fallback ticks; the compensated run adds its lost
    samples, reference delay, feedforward levels and host stalls; a streamed run its
    latency and events."""
    notes: dict = {"fallback_ticks": fallback_ticks}
    if _is_compensated(name):
        notes |= {"lost_samples": run.lost, "reference_delay": reference_delay_ms(run)}
        notes |= {"feedforward_levels": run.levels} if run.levels else {}
        if run.host_stalls is not None:
            counts = {k: v for k, v in run.host_stalls.items() if k != "stalls"}
            notes |= {"host_stalls": counts, "attributed_to_host": host_attribution(run)}
    if run.latency_ms.size:
        notes |= {
            "events": run.record.events,
            "stream_latency_p50_ms": float(np.percentile(run.latency_ms, 50)),
            "stream_latency_p99_ms": float(np.percentile(run.latency_ms, 99)),
        }
    return notes


def teleop_study(
    runs: dict[str, RealtimeRun], gain: float, provenance: dict, title: str
) -> StudyResult:
    """Table IV and Fig. 9 from real-time runs on one q_d stream (method name -> run), cut
    to the shortest; the compensated run adds its lost samples, reference delay, stream
    latency and events. The scripted study and the live session both use it."""
    arm = load_arm()
    arrays = aligned({name: run.record.arrays() for name, run in runs.items()})
    n = min(len(a["actual"]) for a in arrays.values())
    desired = next(iter(arrays.values()))["desired"][:n]
    study = StudyResult(
        name="teleop", title=title, desired=desired, units="rad",
        axes=list(arm.joint_names), provenance=provenance,
    )  # fmt: skip
    repeat = arrays.pop(FLOOR_REPEAT, None)
    if repeat is not None:  # the baseline twice: half of what differs is noise
        study.floor = noise_floor(arrays[floor_method()]["actual"][:n], repeat["actual"][:n])
    for name, rec in arrays.items():
        result = TrackResult(
            desired=desired,
            feedforward=rec["feedforward"][:n],
            command=rec["command"][:n],
            actual=rec["actual"][:n],
            gain=gain,
        )
        notes = run_notes(name, runs[name], int(rec["fallback"][:n].sum()))
        study.runs[name] = MethodRun(
            name, result.feedforward, result, tracking_error(result.actual, desired), 0.0, notes
        )
    return study
