"""Dataset store and collection: atomic writes, resume without duplicates or losses, retries."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict

import numpy as np
import pytest
from fakes.lockstep import CollectRobot as FakeRobot
from fakes.lockstep import first_order_lag

from services.coordinator.runs.collect import Deadline, collect
from services.coordinator.science.trajectories import GeneratorParams, TrainingSetSpec, generate
from shared.dataset import Dataset, DatasetError, RobotRecord, TrajectoryRecord
from shared.messages import TrajectoryResponse
from shared.robot import RobotFaulted
from shared.robot_description import load_arm

ARM = load_arm()
PARAMS = GeneratorParams(n_samples=300, hold_s=0.1, ramp_s=0.5)
SPEC = TrainingSetSpec(n_random=4, n_sinusoid=8, seed=7, params=PARAMS)


def _plan():
    items = [TrajectoryRecord(i.id, i.kind, i.seed) for i in SPEC.items()]
    q_d = {i.id: generate(i, ARM, PARAMS) for i in SPEC.items()}
    return items, q_d


def _create(root):
    items, q_d = _plan()
    ds = Dataset.open_or_create(root, RobotRecord.from_arm(ARM), 100.0, asdict(PARAMS), items)
    return ds, q_d


def _check_complete(ds: Dataset, q_d: dict) -> None:
    assert ds.missing() == []
    data = ds.load_arrays()
    assert [d.id for d in data] == [t.id for t in ds.items]  # each exactly once, in order
    for d in data:
        assert np.array_equal(d.q_d, q_d[d.id])
        assert np.allclose(d.q, first_order_lag(q_d[d.id]))
    files = sorted(p.name for p in (ds.root / "trajectories").iterdir())
    assert files == sorted(f"{t.id}.npz" for t in ds.items)  # no duplicates, no temporaries


def test_meta_is_self_describing(tmp_path) -> None:
    ds, _ = _create(tmp_path / "ds")
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    assert meta["robot"]["arm_fingerprint"] == ARM.fingerprint()
    assert meta["robot"]["joint_names"] == list(ARM.joint_names)
    assert meta["rate_hz"] == 100.0 and meta["generator"]["n_samples"] == 300
    assert meta["trajectories"][0] == {"id": "random-0000", "kind": "random", "seed": 700000}
    reopened = Dataset.open(tmp_path / "ds", expect_arm_fingerprint=ARM.fingerprint())
    assert reopened.items == ds.items and reopened.robot == ds.robot
    with pytest.raises(DatasetError, match="fingerprint"):
        Dataset.open(tmp_path / "ds", expect_arm_fingerprint="ffff")


def test_collect_two_endpoints_share_the_work(tmp_path) -> None:
    ds, q_d = _create(tmp_path / "ds")
    a, b = FakeRobot("a"), FakeRobot("b")
    seen: list[tuple[int, int]] = []
    report = collect(ds, q_d, [a, b], progress=lambda done, total: seen.append((done, total)))
    assert not report.interrupted and report.failed == [] and report.remaining == 0
    assert sorted(report.written) == sorted(q_d) and len(a.calls) + len(b.calls) == 12
    assert report.per_endpoint["a"] + report.per_endpoint["b"] == 12
    assert seen[-1] == (12, 12)
    _check_complete(ds, q_d)
    fp = ds.fingerprint()
    assert fp == Dataset.open(tmp_path / "ds").fingerprint()
    # nothing left to do: a rerun plays no trajectory
    again = collect(ds, q_d, [FakeRobot("c")], progress=False)
    assert again.written == [] and again.skipped == 12 and ds.fingerprint() == fp


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit])
def test_resume_after_interruption_neither_duplicates_nor_loses(tmp_path, exc) -> None:
    ds, q_d = _create(tmp_path / "ds")
    # a "crash" while a write was in flight leaves a temporary file behind
    (tmp_path / "ds" / "trajectories" / "sinusoid-0003.npz.abc.tmp").write_bytes(b"partial")
    crashing = FakeRobot("crashing", fail_after=5, exc=exc)
    if exc is KeyboardInterrupt:
        report = collect(ds, q_d, [crashing], progress=False)
        assert report.interrupted
    else:  # an unexpected process-level exit propagates, finished trajectories stay
        with pytest.raises(SystemExit):
            collect(ds, q_d, [crashing], progress=False)
    done_first = ds.completed()
    assert len(done_first) == 5  # the 6th was in flight: not written
    first_bytes = {t: (ds.root / "trajectories" / f"{t}.npz").read_bytes() for t in done_first}
    ds2, _ = _create(tmp_path / "ds")  # resume = open the same plan again
    healthy = FakeRobot("healthy")
    report2 = collect(ds2, q_d, [healthy], progress=False)
    assert report2.skipped == 5 and len(report2.written) == 7 and len(healthy.calls) == 7
    assert not set(report2.written) & set(done_first)
    for t, b in first_bytes.items():  # finished trajectories were not rewritten
        assert (ds2.root / "trajectories" / f"{t}.npz").read_bytes() == b
    _check_complete(ds2, q_d)


def test_failing_endpoint_is_retired_and_its_work_retried_elsewhere(tmp_path) -> None:
    ds, q_d = _create(tmp_path / "ds")
    broken, good = FakeRobot("broken", fail_after=0), FakeRobot("good")
    report = collect(ds, q_d, [broken, good], progress=False)
    assert "broken" in report.retired and report.failed == []
    assert report.failures and all(f.endpoint == "broken" for f in report.failures)
    assert report.per_endpoint["good"] == 12
    _check_complete(ds, q_d)


class Faulting(FakeRobot):
    """A robot that faults (an e-stop) after `fail_after` trajectories: RobotFaulted."""

    def __init__(self, robot: str, fail_after: int):
        super().__init__(
            robot, fail_after, lambda _m: RobotFaulted(robot, "robot reports an e-stop")
        )


def test_a_faulted_robot_is_retired_at_once_and_the_others_finish(tmp_path) -> None:
    """One robot faults: retired at its first refusal (no retry on it), its trajectory goes
    back on the queue uncounted and the healthy robot collects everything."""
    ds, q_d = _create(tmp_path / "ds")
    faulted, good = Faulting("a", fail_after=1), FakeRobot("b")
    report = collect(ds, q_d, [faulted, good], progress=False)
    assert report.retired == ["a"] and report.failed == [] and report.failures == []
    assert len(faulted.calls) == 2 and "e-stop" in report.faults["a"]
    assert report.fault_line() == ""  # nothing left to say: the work is done
    _check_complete(ds, q_d)


def test_collect_on_a_faulted_robot_stops_in_one_line_keeping_what_was_written(tmp_path):
    ds, q_d = _create(tmp_path / "ds")
    report = collect(ds, q_d, [Faulting("baxter", fail_after=3)], progress=False)
    assert len(report.written) == 3 and report.remaining == 9 and report.failures == []
    line = report.fault_line()
    assert "\n" not in line and "robot 'baxter' faulted: robot reports an e-stop" in line
    assert "written by this run: 3, kept (3 of 12 on disk, 9 remaining)" in line
    assert sorted(ds.completed()) == sorted(report.written)
    again = collect(ds, q_d, [FakeRobot("baxter")], progress=False)  # once it is ready
    assert len(again.written) == 9
    _check_complete(ds, q_d)


class DyingRobot(FakeRobot):
    """Plays `dies_after` trajectories, then hangs in the next one; `announced()` turns False
    at that moment when `token_goes` (a killed emulator's token), else it stays True (a hang)."""

    def __init__(self, robot: str, dies_after: int, token_goes: bool = True):
        super().__init__(robot)
        self.dies_after, self.token_goes = dies_after, token_goes
        self.dead = threading.Event()

    def announced(self) -> bool:
        return not (self.token_goes and self.dead.is_set())

    def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
        with self.lock:
            n = len(self.calls) + 1
        if n > self.dies_after:
            self.dead.set()
            time.sleep(30)  # the request never returns within the test
        return super().run_trajectory(command, start, reset)


@pytest.mark.parametrize("announced", [True, False], ids=["killed", "hung"])
def test_dead_endpoint_is_noticed_within_seconds_and_its_trajectory_redone(
    tmp_path, announced: bool
) -> None:
    ds, q_d = _create(tmp_path / "ds")
    dying = DyingRobot("dying", dies_after=2, token_goes=announced)

    class Good(FakeRobot):  # starts once `dying` hangs, so it cannot take all the work first
        def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
            dying.dead.wait(10)
            return super().run_trajectory(command, start, reset)

    good = Good("good")
    alive = {"dying": dying.announced, "good": lambda: True}
    # a hang is noticed at the deadline: a short one here (the default waits for at least
    # the robot's own time budget, 5 s, plus 5 s of slack)
    short = Deadline(floor_s=1.0, slack_s=1.0)
    t0 = time.monotonic()
    report = collect(
        ds, q_d, [dying, good], progress=False, max_endpoint_failures=1,
        alive=lambda robot: alive[robot](), deadline=short,
    )  # fmt: skip
    assert time.monotonic() - t0 < 10  # not the 30 s the hung request would take
    assert "dying" in report.retired and report.failed == []
    why = report.failures[0].error
    assert ("liveliness" in why) if announced else ("deadline" in why)
    assert report.per_endpoint["dying"] == 2 and report.per_endpoint["good"] == 10
    _check_complete(ds, q_d)  # every planned trajectory exactly once


def test_all_endpoints_failing_leaves_the_rest_missing(tmp_path) -> None:
    ds, q_d = _create(tmp_path / "ds")
    report = collect(ds, q_d, [FakeRobot("x", fail_after=2)], progress=False)
    assert report.retired == ["x"] and len(report.written) == 2 and report.remaining == 10
    assert len(ds.missing()) == 10


def test_mismatched_plans_and_bad_writes_are_refused(tmp_path) -> None:
    ds, q_d = _create(tmp_path / "ds")
    items, _ = _plan()
    robot = RobotRecord.from_arm(ARM)
    with pytest.raises(DatasetError, match="different ones"):
        Dataset.open_or_create(tmp_path / "ds", robot, 100.0, asdict(PARAMS), items[:-1])
    with pytest.raises(DatasetError, match="different rate_hz"):
        Dataset.open_or_create(tmp_path / "ds", robot, 50.0, asdict(PARAMS), items)
    with pytest.raises(DatasetError, match="already holds"):
        Dataset.create(tmp_path / "ds", robot, 100.0, {}, items)
    with pytest.raises(DatasetError, match="not planned"):
        ds.write("other", q_d["random-0000"], q_d["random-0000"])
    with pytest.raises(DatasetError, match="must be"):
        ds.write("random-0000", q_d["random-0000"], q_d["random-0000"][:, :6])
    bad = q_d["random-0000"].copy()
    bad[3, 3] = np.nan
    with pytest.raises(DatasetError, match="NaN"):
        ds.write("random-0000", q_d["random-0000"], bad)
    assert ds.completed() == []
    with pytest.raises(DatasetError, match="not a dataset"):
        Dataset.open(tmp_path / "nowhere")


def test_collect_stores_what_the_robot_applied(tmp_path) -> None:
    """A Robot's TrajectoryResponse goes to disk whole: position, applied and flags."""

    class Clamping(FakeRobot):
        def run_trajectory(self, command, start=None, reset=True) -> TrajectoryResponse:
            resp = super().run_trajectory(command, start, reset)
            resp.applied = np.clip(command, -0.5, 0.5)  # what a safety filter would send
            resp.flags = (resp.applied != command).any(axis=1).astype(np.int64)
            return resp

    ds, q_d = _create(tmp_path / "ds")
    report = collect(ds, q_d, [Clamping("baxter"), Clamping("baxter")], progress=False)
    assert set(report.per_endpoint) == {"baxter", "baxter-1"}  # ids made unique
    for d in ds.load_arrays():
        assert np.array_equal(d.applied, np.clip(q_d[d.id], -0.5, 0.5))
        assert np.array_equal(d.flags, (d.applied != q_d[d.id]).any(axis=1))
    assert any(d.flags.any() for d in ds.load_arrays())  # the check above saw a clamp


def test_deadline_follows_the_slowest_pace_never_below_the_robots_budget() -> None:
    d = Deadline(margin=3.0, floor_s=5.0, slack_s=5.0)
    assert d.seconds(25.0) == 5.0 + 3 * 25.0  # before a measurement: real time
    for wall in (0.5, 5.0, 1.0):  # 25 s of motion each; the middle one on a loaded host
        d.measured(25.0, wall)
    assert d.slowest_pace == 0.2  # the slowest, not the fastest (0.02)
    assert d.seconds(25.0) == 5.0 + 25.0  # the robot's own budget: real time, here
    assert d.seconds(1.0) == 5.0 + 5.0  # short: the 5 s floor
    d.measured(25.0, 50.0)  # slower than real time
    assert d.seconds(25.0) == 5.0 + 3 * 25.0 * 2.0


def test_ctrl_c_in_the_main_thread_keeps_finished_work(tmp_path) -> None:
    import _thread
    import time

    ds, q_d = _create(tmp_path / "ds")

    class CtrlC(FakeRobot):
        def run_trajectory(self, command, start=None, reset=True):
            q = super().run_trajectory(command, start, reset)
            if len(self.calls) == 3:
                _thread.interrupt_main()  # what Ctrl-C does: KeyboardInterrupt in main
                time.sleep(0.3)  # this trajectory is still in flight when it arrives
            return q

    report = collect(ds, q_d, [CtrlC("a")], progress=False)
    assert report.interrupted and len(report.written) == 3  # the in-flight one finished
    assert len(ds.completed()) == 3
    collect(ds, q_d, [FakeRobot("b")], progress=False)
    _check_complete(ds, q_d)


@pytest.mark.integration
def test_collect_command_against_two_emulators(tmp_path, zenoh_router) -> None:
    import subprocess
    import sys
    from pathlib import Path

    from typer.testing import CliRunner

    from services.coordinator.cli.data import commands
    from services.coordinator.context import CliContext
    from shared.transport import ZenohSettings, open_session, wait_for_service

    repo = Path(__file__).resolve().parents[1]
    endpoint = zenoh_router.endpoint
    procs = []
    try:
        for rid in ("coll", "coll-2"):
            cmd = [sys.executable, "-m", "services.robot_emulator", "--robot", rid]
            log = open(tmp_path / f"{rid}.log", "w")  # noqa: SIM115 (child keeps it)
            procs.append(
                subprocess.Popen([*cmd, "--connect", endpoint], cwd=repo, stdout=log, stderr=log)
            )
        with open_session(ZenohSettings(connect=(endpoint,))) as s:
            for rid in ("coll", "coll-2"):
                wait_for_service(s, "robot_emulator", robot=rid, timeout=60)
        ctx = CliContext(
            settings=ZenohSettings(connect=(endpoint,)), robot="coll", workdir=tmp_path,
            embedded=False,
        )  # fmt: skip
        argv = ["collect", "--dataset", str(tmp_path / "ds"), "--random", "1"]
        argv += ["--sinusoid", "2", "--segments", "1", "--length", "600"]
        res = CliRunner().invoke(commands, argv, obj=ctx)
        assert res.exit_code == 0, res.output
        ds = Dataset.open(tmp_path / "ds", expect_arm_fingerprint=ARM.fingerprint())
        assert ds.missing() == [] and len(ds.completed()) == 4
        for d in ds.load_arrays():
            assert d.q.shape == (600, 7) and np.all(np.isfinite(d.q))
            # the arm moved (lagging, so not equal to the command) and followed it
            assert 0 < np.abs(d.q - d.q_d).max() < 0.5
        again = CliRunner().invoke(commands, argv, obj=ctx)
        assert again.exit_code == 0
        assert "4/4 already collected" in " ".join(again.output.split())
        out = " ".join(res.output.split())
        assert "'coll'" in out and "'coll-2'" in out, out  # both emulators were used
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(10)
