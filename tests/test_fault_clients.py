"""Robot faults end to end, at the clients (issue 24): each fault class of the robot contract
(docs/protocol.md point 9), made by a fake that fails like the real server (tests/fakes/),
hits a client mid-run: `flextrack collect`, a lockstep study, a teleop replay. Each must end
with the four outcomes:

1. the arm holding: every state after it flags FLAG_FAULT and FLAG_WATCHDOG_HOLD, no command
   applied (and a standard robot left in halt when the bridge exits, code 3);
2. commands refused with the robot's reason (`RobotFaulted`, robot/info "fault");
3. the client stopped in one line naming the robot's reason;
4. nothing recorded lost: the trajectories written stay valid and the one in flight is not
   on disk (no temporary either); the study done so far is saved as <name>_partial; the
   replay keeps every tick it played.

The whole matrix is slow (one fake and one bridge per case, ~10 s each); three cases, one
per client, run by default.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import typer
from fakes.bridged import BridgedRobot, stop_fake

from services.coordinator.cli.data import _print_collected
from services.coordinator.cli.experiments import run_named_study
from services.coordinator.cli.output import console
from services.coordinator.clients.live import Live
from services.coordinator.clients.robot import RobotClient
from services.coordinator.context import CliContext
from services.coordinator.results.study_store import load_study
from services.coordinator.runs.collect import collect
from services.coordinator.runs.teleop_replay import run_baseline_replay
from services.coordinator.science.experiments import ExperimentConfig, StudyInterrupted
from services.coordinator.science.realtime import FAULTED
from services.coordinator.science.studies import STUDIES, Study
from shared.dataset import Dataset, RobotRecord, TrajectoryRecord
from shared.messages import FLAG_FAULT, FLAG_WATCHDOG_HOLD
from shared.robot import RobotFaulted
from shared.robot_description import load_arm
from shared.transport import ZenohSettings

pytestmark = pytest.mark.integration
ARM = load_arm()
STD = ("--robot", "baxter-left")


@dataclass(frozen=True)
class Fault:
    script: str  # the fake server
    args: tuple[str, ...]  # its arguments
    make: Callable[[BridgedRobot], None]  # what fails on it
    reason: str  # what the bridge's reason must say
    halts: bool = False  # a standard robot the bridge can still put in halt on exit


def _signal(sig: int) -> Callable[[BridgedRobot], None]:
    return lambda r: r.signal(sig)


def _kill(r: BridgedRobot) -> None:
    r.fake.kill()
    r.fake.wait(10)


FAULTS = {
    "link_drop": Fault("baxter_rr.py", (), _kill, "link to the robot lost"),
    "silent_drop": Fault("std_robot_rr.py", STD, _signal(signal.SIGSTOP), "link is silent"),
    "frozen_server": Fault("baxter_rr.py", (), _signal(signal.SIGSTOP), "deadline"),
    "estop": Fault("std_robot_rr.py", STD, _signal(signal.SIGUSR1), "e-stop", halts=True),
    "disable": Fault("std_robot_rr.py", STD, _signal(signal.SIGALRM), "not enabled", halts=True),
    "comm_failure": Fault(
        "std_robot_rr.py", STD, _signal(signal.SIGWINCH), "communication_failure", halts=True
    ),
    "error_flag": Fault("std_robot_rr.py", STD, _signal(signal.SIGPWR), "error", halts=True),
    "estop_unreported": Fault("baxter_rr.py", (), _signal(signal.SIGUSR1), "e-stopped"),
    "stale_timestamp": Fault(
        "std_robot_rr.py", STD, _signal(signal.SIGHUP), "timestamp", halts=True
    ),
    "slow_server": Fault("baxter_rr.py", ("--slow-s", "3"), _signal(signal.SIGHUP), "deadline"),
}
DEFAULT = {("estop_unreported", "collect"), ("estop", "study"), ("link_drop", "teleop")}


def _ramp(rows: int, amplitude: float = 0.05) -> np.ndarray:
    """q_d from home: joint 0 ramps by `amplitude` and back (rad), gently."""
    s = np.sin(np.linspace(0.0, np.pi, rows)) * amplitude
    return ARM.home + np.outer(s, np.eye(7)[0])


def _when(ready: Callable[[], bool], then: Callable[[], None]) -> threading.Thread:
    """Run `then` once `ready()` (polled): the fault, at a chosen point of the client's run."""

    def wait() -> None:
        t_end = time.monotonic() + 60
        while not ready() and time.monotonic() < t_end:
            time.sleep(0.02)
        then()

    thread = threading.Thread(target=wait, daemon=True)
    thread.start()
    return thread


def _collect(r: BridgedRobot, make: Callable[[], None], tmp_path) -> str:
    """collect of 4 short trajectories; the fault once the first is on disk."""
    plan = {f"t{i}": _ramp(150, 0.03 + 0.01 * i) for i in range(4)}
    records = [TrajectoryRecord(tid, "ramp", i) for i, tid in enumerate(plan)]
    ds = Dataset.create(tmp_path / "ds", RobotRecord.from_arm(ARM), 100.0, {}, records)
    with RobotClient(r.session, r.robot) as robot:
        _when(lambda: bool(ds.completed()), make)
        report = collect(ds, plan, [robot], progress=False)
    with console.capture() as out, pytest.raises(typer.Exit) as stop:
        _print_collected(report)
    assert stop.value.exit_code == 1
    on_disk = Dataset.open(ds.root)
    assert report.written and on_disk.completed() == sorted(report.written)
    assert all(on_disk.problem(t) is None for t in on_disk.completed())
    assert not list(ds.root.rglob("*.tmp")), "a half-written trajectory was left"
    for tid in on_disk.completed():
        np.testing.assert_allclose(on_disk.load(tid).q_d, plan[tid])
    return out.get()


class _FaultAfter:
    """A RobotClient whose `after`-th step makes the fault (the rest passes through)."""

    def __init__(self, robot: RobotClient, after: int, make: Callable[[], None]):
        self._robot, self._after, self._make, self.steps = robot, after, make, 0

    def step(self, command: np.ndarray):
        self.steps += 1
        if self.steps == self._after:
            threading.Thread(target=self._make, daemon=True).start()
        return self._robot.step(command)

    def __getattr__(self, name: str):
        return getattr(self._robot, name)


def _study(r: BridgedRobot, make: Callable[[], None], tmp_path, monkeypatch) -> str:
    """A lockstep study (baseline, then its noise floor); the fault early in the floor run."""
    desired = _ramp(200)
    monkeypatch.setitem(STUDIES, "faultcheck", Study("faultcheck", "fault check",
                                                     lambda _arm, _n: desired))  # fmt: skip
    ctx = CliContext(settings=ZenohSettings(connect=(r.endpoint,)), robot=r.robot,
                     workdir=tmp_path)  # fmt: skip
    with RobotClient(r.session, r.robot) as client:
        robot = _FaultAfter(client, len(desired) + 20, make)
        env = Live(node=None, services=None, robot=robot, inference=None)  # type: ignore[arg-type]
        cfg = ExperimentConfig(methods=("baseline",), noise_floor=True)
        with pytest.raises(StudyInterrupted) as stop:
            run_named_study(ctx, env, "faultcheck", cfg, {}, samples=len(desired))
    saved = load_study(ctx.paths.studies, "faultcheck_partial")
    assert saved is not None and list(saved.runs) == ["baseline"], "the study done was lost"
    assert saved.runs["baseline"].result.actual.shape == desired.shape
    assert "faulted" in saved.provenance["partial"]
    return str(stop.value)


def _teleop(r: BridgedRobot, make: Callable[[], None], _tmp_path) -> str:
    """A teleop replay (feedforward mode at the bridge); the fault after ~1 s of it."""
    stream = _ramp(500)
    with RobotClient(r.session, r.robot) as robot:
        env = Live(node=SimpleNamespace(session=r.session), services=None, robot=robot,
                   inference=None)  # type: ignore[arg-type]  # fmt: skip
        n0 = len(r.states)
        _when(lambda: sum(s.command_seq >= 50 for s in r.states[n0:]) > 0, make)
        run = run_baseline_replay(env, stream, gain=0.3, lookahead=0, slack=5)  # type: ignore[arg-type]
    assert run.ended == FAULTED, run.ended
    played = len(run.record.command)
    assert 40 <= played < len(stream), played  # every tick played before the fault is kept
    assert len(run.record.actual) == len(run.record.desired) == played
    return run.fault


CLIENTS = {"collect": _collect, "study": _study, "teleop": _teleop}
CASES = [
    pytest.param(f, c, id=f"{f}-{c}", marks=() if (f, c) in DEFAULT else pytest.mark.slow)
    for f in FAULTS
    for c in CLIENTS
]


@pytest.mark.parametrize("fault,client", CASES)
def test_a_fault_mid_run_stops_the_client_in_one_line_and_loses_nothing(
    faulty, tmp_path, monkeypatch, fault, client
):
    f = FAULTS[fault]
    r = faulty(f.script, f.args).up()
    r.wait_flag(FLAG_FAULT, present=False)
    args = (tmp_path, monkeypatch) if client == "study" else (tmp_path,)
    line = CLIENTS[client](r, lambda: f.make(r), *args).strip()
    print(f"{fault}-{client}: {line}")
    # 3. one line, with the robot's reason
    assert "\n" not in line and "faulted" in line and f.reason in line, line
    # 2. refused with the reason, and robot/info says it
    with RobotClient(r.session, r.robot, timeout=5.0) as again, pytest.raises(RobotFaulted) as no:
        again.step(ARM.home)
    assert f.reason in no.value.reason and f.reason in r.info().parameters["fault"]
    # 1. holding: every state since flags the fault and the hold, no command applied (a
    # slow server's ticks each wait out the call deadline: a few states a second then)
    n, t_end = len(r.states), time.monotonic() + 3.0
    while len(r.states) < n + 5 and time.monotonic() < t_end:
        time.sleep(0.05)
    after = r.states[n:]
    assert after and all(s.flags & FLAG_FAULT and s.flags & FLAG_WATCHDOG_HOLD for s in after)
    assert all(s.command_seq == -1 for s in after)
    r.bridge.stop(code=3)  # exits "stopped while faulted"
    if f.halts:
        assert stop_fake(r.fake)["mode"] == "halt"


def test_the_stop_line_is_one_line_on_a_narrow_terminal(monkeypatch):
    """The CLI's error line (every FlextrackError, RobotFaulted among them) is never wrapped
    at the terminal's width: one line, whole, as a log or a grep keeps it."""
    import io

    from rich.console import Console

    from services.coordinator.cli import output

    buf = io.StringIO()
    monkeypatch.setattr(output, "console", Console(file=buf, width=40))
    output.error_line(str(RobotFaulted("baxter", "robot reports an e-stop (state flags 0x4)")))
    assert buf.getvalue().count("\n") == 1 and "holds the arm" in buf.getvalue()
