"""The paper's tracking studies (Section V) as plain functions over two small interfaces.

A study takes a desired joint trajectory q_d, computes each method's feedforward q_f
(science/methods.py, one registry entry per method), runs the control law
q_c(t+1) = q_f(t+1) - k (q(t) - q_d(t)) against the robot in lockstep, and measures the
error per joint (or per Cartesian axis through forward kinematics).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from services.coordinator.science.cartesian import tool_positions
from services.coordinator.science.control import DEFAULT_GAIN, TrackResult, track
from services.coordinator.science.methods import (
    FeedforwardInputs,
    Inference,
    Progress,
    lockstep_methods,
    method_title,
    quiet,
)
from services.coordinator.science.metrics import TrackingError, noise_floor, tracking_error
from shared.errors import FlextrackError
from shared.robot import Robot
from shared.robot_description import ArmDescription


@dataclass(frozen=True)
class ExperimentConfig:
    gain: float = DEFAULT_GAIN  # k of the feedback term
    model_ilc_iterations: int = 40  # cap for ILC on the learned model
    robot_ilc_iterations: int = 4  # extra ILC iterations on the robot after a learned q_f
    limit_iterations: int = 12  # robot ILC from q_d for the "limit" column
    # Play the baseline twice: the run-to-run noise floor and each method's share of the
    # learnable error (baseline - floor) in the report. One extra run per study.
    noise_floor: bool = True
    methods: tuple[str, ...] = field(default_factory=lockstep_methods)


@dataclass
class MethodRun:
    method: str
    feedforward: np.ndarray  # q_f, N x J
    result: TrackResult
    error: TrackingError  # per joint (rad) or per axis (m)
    seconds: float  # wall time to compute q_f
    notes: dict = field(default_factory=dict)  # iteration histories, trial counts


@dataclass
class StudyResult:
    name: str  # "sinusoid", "random", "cartesian", "teleop"
    title: str
    desired: np.ndarray
    units: str  # "rad" or "m"
    axes: list[str]  # joint names or "x", "y", "z"
    runs: dict[str, MethodRun] = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)  # dataset, checkpoints, seed, gain
    floor: TrackingError | None = None  # run-to-run noise floor (metrics.noise_floor)

    def errors(self) -> dict[str, TrackingError]:
        return {m: r.error for m, r in self.runs.items()}


def run_with_feedback(
    robot: Robot, desired: np.ndarray, feedforward: np.ndarray, gain: float
) -> TrackResult:
    """Rest at q_d(0), then close the loop tick by tick over lockstep step mode."""
    state = robot.reset(desired[0])
    return track(
        lambda q_c: robot.step(q_c).position, desired, feedforward, gain, initial=state.position
    )


PARTIAL = "_partial"  # suffix of a study saved when it stopped part-way (never reused whole)


class StudyInterrupted(FlextrackError, RuntimeError):
    """A study stopped part-way (a service died, a replay failed); `study` holds what was
    done, named <name>_partial and marked in its provenance, for the caller to save."""

    def __init__(self, message: str, study: StudyResult) -> None:
        super().__init__(message)
        self.study = study


def interrupted(study: StudyResult, why: str) -> StudyInterrupted:
    """`study` as it stands, renamed <name>_partial and marked `partial`, in the exception."""
    study.name = study.name if study.name.endswith(PARTIAL) else study.name + PARTIAL
    study.provenance["partial"] = why
    done = ", ".join(study.runs) or "nothing"
    return StudyInterrupted(f"study {study.name[: -len(PARTIAL)]} stopped: {why} (done: {done})",
                            study)  # fmt: skip


def run_study(
    name: str,
    title: str,
    desired: np.ndarray,
    robot: Robot,
    inference: Inference | None,
    arm: ArmDescription,
    cfg: ExperimentConfig | None = None,
    cartesian: bool = False,
    log: Progress = quiet,
) -> StudyResult:
    """Every configured method on one trajectory; Cartesian studies measure x, y, z errors."""
    cfg = cfg or ExperimentConfig()
    desired = np.asarray(desired, float)
    study = StudyResult(
        name=name,
        title=title,
        desired=desired,
        units="m" if cartesian else "rad",
        axes=["x", "y", "z"] if cartesian else list(arm.joint_names),
        provenance={"gain": cfg.gain, "samples": len(desired)},
    )
    desired_xyz = tool_positions(arm, desired) if cartesian else None
    inputs = FeedforwardInputs(desired, robot, inference, cfg, arm, log)
    for method in cfg.methods:
        title = method_title(method)
        log(f"{name}: {title}")
        t0 = time.perf_counter()
        try:
            q_f, notes = inputs.compute(method)
            seconds = time.perf_counter() - t0
            result = run_with_feedback(robot, desired, q_f, cfg.gain)
        except FlextrackError as exc:  # the methods done so far are kept
            raise interrupted(study, f"{title}: {exc}") from exc
        if cartesian:
            error = tracking_error(tool_positions(arm, result.actual), desired_xyz)
            notes["joint_error"] = tracking_error(result.actual, desired).to_dict()
        else:
            error = tracking_error(result.actual, desired)
        study.runs[method] = MethodRun(method, q_f, result, error, seconds, notes)
        log(f"{name}: {title}: mean l2 {error.mean_l2:.4f} {study.units}")
    if cfg.noise_floor and "baseline" in study.runs:
        try:
            study.floor = _noise_floor(study, robot, arm, cfg, cartesian)
        except FlextrackError as exc:  # every method is done: keep them
            raise interrupted(study, f"noise floor: {exc}") from exc
        log(f"{name}: noise floor: mean l2 {study.floor.mean_l2:.4f} {study.units}")
    return study


def _noise_floor(
    study: StudyResult, robot: Robot, arm: ArmDescription, cfg: ExperimentConfig, cartesian: bool
) -> TrackingError:
    """The baseline played again: half of what differs between the two runs is noise."""
    first = study.runs["baseline"].result.actual
    again = run_with_feedback(robot, study.desired, study.desired, cfg.gain).actual
    if cartesian:
        first, again = tool_positions(arm, first), tool_positions(arm, again)
    return noise_floor(first, again)
