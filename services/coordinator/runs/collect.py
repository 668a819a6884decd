"""Open-loop data collection (q_c = q_d) fanned out over robots. No Zenoh in here.

    ds = Dataset.open_or_create(...)
    report = collect(ds, lambda tid: q_d_by_id[tid], robots, alive=announced)
    report.written, report.failed, report.interrupted

The robots are `shared.robot.Robot`s (the coordinator's RobotClient; numpy fakes in tests):
each trajectory is played with `run_trajectory(q_d, start=q_d[0], reset=True)` and its
TrajectoryResponse stored (position, and what was applied after safety). One worker thread
per robot pulls trajectory ids from a shared queue, so N emulators give about N times the
throughput (each emulator is its own process; the threads here only wait on replies). Every
finished trajectory is written atomically by `Dataset.write`; ids already on disk are
skipped, so rerunning after a crash or Ctrl-C continues where it stopped without duplicates
or losses. A trajectory whose robot fails is put back on the queue for another robot; a
robot that fails `max_endpoint_failures` times in a row is retired. A robot that reports a
fault (`RobotFaulted`: link lost, e-stop, ...; it refuses every command and holds the arm) is
retired at once and its trajectory goes back on the queue uncounted (it is the robot's
failure, not the trajectory's): the other robots go on, and with none left the run stops
with `report.faults` saying why, in one line (`fault_line`). The trajectory in flight is
then simply not written: `Dataset.write` is atomic, nothing half-written is ever on disk.

A dead robot is noticed within seconds, not after a long request timeout: the request runs
on a thread of its own while the worker polls `alive(robot_id)` (its liveliness token, gone
as soon as the process dies, or after Zenoh's lease when it hangs) and the trajectory's
`Deadline` (a hung robot that still announces itself). On either, the trajectory goes back
on the queue at once and a lost robot is retired; a late reply of an abandoned request is
discarded, so nothing is written twice.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.coordinator.runs.progress import progress_bar
from shared.dataset import Dataset
from shared.errors import FlextrackError
from shared.robot import ImplausibleEndpoint, Robot, RobotFaulted, lag_contradiction


@dataclass
class Deadline:
    """How long one trajectory may take before collect gives up on it and re-queues it: the
    guard against a hung robot that still announces itself (a dead one is noticed sooner, by
    its liveliness token). For a trajectory of `duration` s at real time (rows / rate_hz):

        deadline = slack_s + max(floor_s, duration, margin x duration x slowest pace)

    Never before the robot's own limits: the emulator stops any trajectory at 5 s with
    `time_budget` (docs/security.md), a real arm streams it in real time (duration). pace is
    wall seconds per second of motion (1 / realtime factor), the SLOWEST measured so far over
    all robots of this collection (they share the host and its load); real time (1) before
    the first measurement. Not the fastest (3 x the fastest + 5 s, before): on a loaded host
    one trajectory can take many times another, and one given up on while its robot still
    plays it is re-queued for nothing (the containerised demo re-queued trajectories that
    way) while that robot answers the next request busy. One Deadline per collection: it
    keeps the measurements."""

    margin: float = 3.0  # x the slowest measured pace
    floor_s: float = 5.0  # the emulator's trajectory budget (its REQUEST_BUDGET_S)
    slack_s: float = 5.0  # transport, the reset to the start pose, a loaded host's scheduling
    slowest_pace: float = 0.0  # measured wall s per motion s; 0 until the first trajectory
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def seconds(self, duration_s: float) -> float:
        pace = self.slowest_pace or 1.0
        return self.slack_s + max(self.floor_s, duration_s, self.margin * duration_s * pace)

    def measured(self, duration_s: float, wall_s: float) -> None:
        """One trajectory of `duration_s` s of motion took `wall_s` s, request to reply."""
        with self._lock:
            self.slowest_pace = max(self.slowest_pace, wall_s / max(duration_s, 1e-9))


class EndpointLost(FlextrackError, RuntimeError):
    """The robot stopped announcing itself mid-trajectory."""


def _run_watched(
    robot: Robot, q_d: np.ndarray, alive: Callable[[], bool], deadline_s: float,
    poll_s: float = 0.1,
) -> object:  # fmt: skip
    """robot.run_trajectory on a thread of its own, abandoned if the robot dies or is late
    (its late reply, if any, is dropped with the thread)."""
    box: dict[str, object] = {}
    done = threading.Event()

    def call() -> None:
        try:
            box["ok"] = robot.run_trajectory(q_d, start=q_d[0], reset=True)
        except BaseException as e:  # handed to the worker below
            box["err"] = e
        done.set()

    threading.Thread(target=call, daemon=True, name="collect-request").start()
    limit = time.monotonic() + deadline_s
    while not done.wait(poll_s):
        if not alive():
            raise EndpointLost("endpoint no longer announced (liveliness token gone)")
        if time.monotonic() > limit:
            raise TimeoutError(f"no reply within its {deadline_s:.1f} s deadline")
    if "err" in box:
        err = box["err"]
        # a query that ended without a reply: the robot died mid-request (its token goes a
        # moment later), which is what to say, not the request's "no reply within 600 s"
        if isinstance(err, TimeoutError) and _gone(alive, min(1.0, deadline_s), poll_s):
            raise EndpointLost(
                f"endpoint no longer announced (liveliness token gone): it died mid-trajectory "
                f"({err})"
            ) from err
        raise err  # type: ignore[misc]
    return box["ok"]


def _gone(alive: Callable[[], bool], grace_s: float, poll_s: float) -> bool:
    """Does `alive()` turn False within `grace_s`?"""
    end = time.monotonic() + grace_s
    while alive():
        if time.monotonic() >= end:
            return False
        time.sleep(poll_s / 2)
    return True


@dataclass
class Failure:
    endpoint: str  # which endpoint failed
    trajectory: str  # on which trajectory id
    error: str  # the exception, as text


@dataclass
class CollectReport:
    total: int  # planned trajectories
    skipped: int  # already on disk before this run
    written: list[str] = field(default_factory=list)  # ids written by this run
    failures: list[Failure] = field(default_factory=list)  # every failed attempt
    failed: list[str] = field(default_factory=list)  # ids given up on (max_attempts reached)
    retired: list[str] = field(default_factory=list)  # endpoints that stopped being used
    per_endpoint: dict[str, int] = field(default_factory=dict)  # trajectories per endpoint
    interrupted: bool = False  # Ctrl-C (or KeyboardInterrupt from an endpoint)
    damaged: list[tuple[str, str]] = field(default_factory=list)  # (file, problem) of each
    # file on disk that failed its check and was set aside to be collected again
    faults: dict[str, str] = field(default_factory=dict)  # endpoint -> why it faulted
    seconds: float = 0.0  # wall time of this run

    def fault_line(self) -> str:
        """One line for a run the robots' faults stopped ("" when none did)."""
        if not self.faults or not self.remaining:
            return ""
        return (
            f"collect stopped: {'; '.join(self.faults.values())}. Trajectories written by "
            f"this run: {len(self.written)}, kept ({self.skipped + len(self.written)} of "
            f"{self.total} on disk, {self.remaining} remaining): rerun the same command once "
            "the robot is ready"
        )

    @property
    def remaining(self) -> int:
        return self.total - self.skipped - len(self.written)

    @property
    def per_minute(self) -> float:
        return 60.0 * len(self.written) / self.seconds if self.seconds > 0 else 0.0


def _response_arrays(
    resp: object, n: int, J: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """position, applied, flags of a TrajectoryResponse (a fake may leave out the last two)."""
    q = np.asarray(resp.position, float)  # type: ignore[attr-defined]
    if q.shape != (n, J):
        raise ValueError(f"endpoint returned a {q.shape} response for a ({n}, {J}) command")
    return q, getattr(resp, "applied", None), getattr(resp, "flags", None)


def collect(
    dataset: Dataset,
    trajectories: Mapping[str, np.ndarray] | Callable[[str], np.ndarray],
    robots: Sequence[Robot],
    progress: bool | Callable[[int, int], None] = True,
    max_attempts: int = 3,
    max_endpoint_failures: int = 2,
    alive: Callable[[str], bool] | None = None,
    deadline: Deadline | None = None,
) -> CollectReport:
    """Collect every planned trajectory of `dataset` that is not on disk yet.

    `trajectories` gives q_d (N, J) rad for an id. `progress`: True for a rich progress bar,
    or a callback(done, total) (done counts trajectories on disk). `alive(robot_id)`: is that
    robot still announced (default: always). Returns a CollectReport; Ctrl-C returns with
    `interrupted=True` after the trajectories in flight are finished (a second Ctrl-C
    abandons them; they are then simply not written)."""
    if not robots:
        raise ValueError("collect needs at least one endpoint (is an emulator running?)")
    get = trajectories.__getitem__ if isinstance(trajectories, Mapping) else trajectories
    run = _Collection(dataset, get, list(robots), max_attempts, max_endpoint_failures)
    run.alive = alive or (lambda _robot: True)
    run.deadline = deadline or Deadline()
    return run.run(progress)


def _names(robots: Sequence[Robot]) -> list[str]:
    """Each robot's id, made unique (`endpoint-<i>` for a fake without one)."""
    names: list[str] = []
    for i, r in enumerate(robots):
        name = str(getattr(r, "robot", "") or f"endpoint-{i}")
        names.append(name if name not in names else f"{name}-{i}")
    return names


class _Collection:
    """One collect() call: the shared queue, the report, one worker thread per robot."""

    def __init__(
        self,
        dataset: Dataset,
        get: Callable[[str], np.ndarray],
        robots: list[Robot],
        max_attempts: int,
        max_endpoint_failures: int,
    ) -> None:
        self.dataset, self.get, self.robots = dataset, get, robots
        self.max_attempts, self.max_endpoint_failures = max_attempts, max_endpoint_failures
        dataset.clean_temporaries()
        damaged = dataset.set_aside_damaged()  # a damaged file is collected again
        self.todo = dataset.missing()
        self.report = CollectReport(
            total=len(dataset.items), skipped=len(dataset.items) - len(self.todo), damaged=damaged
        )
        self.J = len(dataset.robot.joint_names)
        self.rate_hz = float(dataset.meta["rate_hz"])
        self.work: queue.Queue[str] = queue.Queue()
        for tid in self.todo:
            self.work.put(tid)
        self.attempts: dict[str, int] = {}
        self.fatal: list[BaseException] = []  # non-Exception raised in a worker, re-raised
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.names = _names(robots)
        self.alive: Callable[[str], bool] = lambda _robot: True  # set by collect()
        self.deadline = Deadline()
        self.report.per_endpoint = dict.fromkeys(self.names, 0)
        self.running = len(self.names)

    def unfinished(self) -> bool:
        return len(self.report.written) + len(self.report.failed) < len(self.todo)

    def play(self, k: int, tid: str) -> None:
        q_d = np.asarray(self.get(tid), float)
        duration = len(q_d) / self.rate_hz
        robot_id = str(getattr(self.robots[k], "robot", ""))
        t0 = time.monotonic()
        resp = _run_watched(
            self.robots[k], q_d, lambda: self.alive(robot_id), self.deadline.seconds(duration)
        )
        self.deadline.measured(duration, time.monotonic() - t0)
        q, applied, flags = _response_arrays(resp, len(q_d), self.J)
        contradiction = lag_contradiction(q_d if applied is None else applied, q)
        if contradiction:
            raise ImplausibleEndpoint(f"{robot_id or 'endpoint'}: {contradiction}; not recorded")
        self.dataset.write(tid, q_d=q_d, q=q, applied=applied, flags=flags)

    def failed(self, name: str, tid: str, e: Exception, strikes: int) -> int:
        """Record a failed attempt and requeue (or give up on) its trajectory; the endpoint's
        strikes after it (a lost endpoint is retired at once: its work is requeued)."""
        if isinstance(e, RobotFaulted):  # the robot's failure: retired, the trajectory kept
            with self.lock:
                self.report.faults[name] = str(e)
                self.report.retired.append(name)
                self.work.put(tid)
            return self.max_endpoint_failures
        retire = isinstance(e, EndpointLost | ImplausibleEndpoint)  # no second chance
        strikes = self.max_endpoint_failures if retire else strikes + 1
        with self.lock:
            self.report.failures.append(Failure(name, tid, f"{type(e).__name__}: {e}"))
            self.attempts[tid] = self.attempts.get(tid, 0) + 1
            if self.attempts[tid] >= self.max_attempts:
                self.report.failed.append(tid)
            else:
                self.work.put(tid)  # another endpoint (or this one) retries it
            if strikes >= self.max_endpoint_failures:
                self.report.retired.append(name)  # its work stays queued for the others
        return strikes

    def worker(self, k: int) -> None:
        name, strikes = self.names[k], 0
        while not self.stop.is_set() and self.unfinished():
            try:
                tid = self.work.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.play(k, tid)
            except Exception as e:
                strikes = self.failed(name, tid, e, strikes)
                if strikes >= self.max_endpoint_failures:
                    return
                continue
            except BaseException as e:  # Ctrl-C, SystemExit: stop everyone, keep what is done
                self.work.put(tid)
                self.fatal.append(e)
                self.stop.set()
                return
            strikes = 0
            with self.lock:
                self.report.written.append(tid)
                self.report.per_endpoint[name] += 1

    def thread(self, k: int) -> None:
        try:
            self.worker(k)
        finally:
            with self.lock:
                self.running -= 1

    def wait(self, bar: _Bar) -> None:
        # Poll with sleep rather than Thread.join: a KeyboardInterrupt delivered during
        # join() leaves the thread looking finished on CPython 3.11 (join then returns early).
        while self.running > 0:
            time.sleep(0.1)
            bar.update(self.report.skipped + len(self.report.written))

    def run(self, progress: bool | Callable[[int, int], None]) -> CollectReport:
        report = self.report
        t0 = time.monotonic()
        bar = _Bar(progress, report.total, report.skipped)
        try:
            for k in range(len(self.names)):
                threading.Thread(
                    target=self.thread, args=(k,), daemon=True, name=f"collect-{k}"
                ).start()
            self.wait(bar)
        except KeyboardInterrupt:
            report.interrupted = True
            self.stop.set()  # workers finish (and write) the trajectory in flight, then stop
            # a second Ctrl-C abandons the in-flight trajectories: they are not written
            with contextlib.suppress(KeyboardInterrupt):
                self.wait(bar)
        finally:
            bar.update(report.skipped + len(report.written))
            bar.close()
            report.seconds = time.monotonic() - t0
        if any(isinstance(e, KeyboardInterrupt) for e in self.fatal):
            report.interrupted = True
        elif self.fatal:
            raise self.fatal[0]
        return report


class _Bar:
    """rich progress bar, a callback, or nothing."""

    def __init__(self, progress: bool | Callable[[int, int], None], total: int, done: int) -> None:
        self.callback = progress if callable(progress) else None
        self.total = total
        self.rich = None
        if progress is True:
            self.rich = progress_bar()
            self.task = self.rich.add_task(
                "collect", total=total, completed=done, label="collect", detail=""
            )
            self.rich.start()

    def update(self, done: int) -> None:
        if self.callback is not None:
            self.callback(done, self.total)
        if self.rich is not None:
            self.rich.update(self.task, completed=done)

    def close(self) -> None:
        if self.rich is not None:
            self.rich.stop()
