"""Robot Raconteur bridge: safety filter and motions (pure), then end to end on loopback:
a fake Baxter RR service (tests/fake_baxter_rr.py) -> `python -m services.rr_bridge` ->
`flextrack check-robot`."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from services.coordinator.cmd_deploy import commands
from services.coordinator.context import CliContext
from services.rr_bridge.bridge import Bridge, Motion, slow_path
from services.rr_bridge.config import BridgeConfig
from services.rr_bridge.safety import CommandRejected, SafetyFilter
from shared.messages import FLAG_CLAMPED, FLAG_RATE_LIMITED, FLAG_STALE_DROPPED, FLAG_WATCHDOG_HOLD
from shared.robot_description import load_arm
from shared.transport import Router, ZenohSettings, free_port, open_session, wait_for_service

REPO = Path(__file__).resolve().parents[1]
ARM = load_arm()


def _filter() -> SafetyFilter:
    f = SafetyFilter(ARM.lower, ARM.upper, ARM.velocity_limit, 100.0, 0.2)
    f.reset(ARM.home)
    return f


def test_filter_clamps_rate_limits_and_flags():
    f = _filter()
    far = ARM.upper + 1.0
    assert f.submit(far, seq=1, now=0.0)
    q, flags, seq = f.step(now=0.01)
    assert flags & FLAG_CLAMPED and flags & FLAG_RATE_LIMITED and seq == 1
    assert np.all(np.abs(q - ARM.home) <= ARM.velocity_limit / 100 + 1e-12)
    for k in range(2, 400):  # approach the clamped target over many ticks, never past it
        f.submit(far, seq=k, now=k * 0.01)
        q, _, _ = f.step(now=k * 0.01)
        assert np.all(q <= ARM.upper)
    np.testing.assert_allclose(q, ARM.upper)


def test_filter_rejects_bad_drops_stale_and_holds():
    f = _filter()
    for bad in (np.zeros(6), np.full(7, np.nan), np.full(7, np.inf)):
        with pytest.raises(CommandRejected):
            f.submit(bad, seq=5, now=0.0)
    target = ARM.home + 0.001
    assert f.submit(target, seq=10, now=0.0)
    assert not f.submit(ARM.home + 0.002, seq=9, now=0.0)  # older seq: dropped
    q, flags, seq = f.step(now=0.01)
    assert flags & FLAG_STALE_DROPPED and seq == 10
    np.testing.assert_allclose(q, target)
    q_hold, flags, _ = f.step(now=0.5)  # 0.5 s without a command
    assert flags & FLAG_WATCHDOG_HOLD
    np.testing.assert_allclose(q_hold, target)
    assert f.submit(ARM.home, seq=1, now=0.6), "after a hold a new stream may restart its seq"


def test_slow_path_respects_speed_and_ends_at_goal():
    start, goal = ARM.home, ARM.home + np.linspace(-0.5, 0.5, 7)
    rows = slow_path(start, goal, speed=0.3, rate_hz=100.0)
    np.testing.assert_allclose(rows[-1], goal)
    speed = np.abs(np.diff(np.vstack([start, rows]), axis=0)) * 100.0
    assert speed.max() <= 0.3 * 1.001


class LagArm:
    """A first-order position servo advanced one 10 ms tick per `command` (no clock)."""

    def __init__(self, q0: np.ndarray, tau: float = 0.05):
        self.q, self.qd, self.cmd, self.alpha = q0.copy(), np.zeros_like(q0), q0.copy(), 0.01 / tau
        self.commands: list[np.ndarray] = []

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return self.q.copy(), self.qd.copy()

    def command(self, position: np.ndarray) -> None:
        self.commands.append(position.copy())
        new = self.q + self.alpha * (position - self.q)
        self.qd, self.q = (new - self.q) / 0.01, new

    def close(self) -> None:
        pass


def _spin(bridge: Bridge, stop: threading.Event) -> None:
    t = 0.0
    while not stop.is_set():
        t += 0.01
        bridge.tick(t)
        stop.wait(0.0005)


def test_bridge_motions_row_convention_and_settling():
    arm = LagArm(ARM.home)
    bridge = Bridge(arm, ARM, BridgeConfig(url="rr+tcp://unused", settle_timeout_s=3.0))
    bridge._motions.append(Motion(rows=ARM.home[None, :]))  # as if a query were playing
    assert not bridge.submit(ARM.home, 1, 0.0), "real-time commands wait while a motion plays"
    bridge._motions.clear()
    stop = threading.Event()
    thread = threading.Thread(target=_spin, args=(bridge, stop), daemon=True)
    thread.start()
    try:
        rows = ARM.home + np.outer(np.linspace(0, 0.05, 30), np.ones(7))
        m = bridge.run(Motion(rows=rows), timeout=10)
        assert len(m.position) == len(m.applied) == 30
        np.testing.assert_allclose(m.applied, rows)  # slow enough: nothing limited
        # response row i is what the arm read one tick after row i was commanded
        lag = ARM.home.copy()
        for i, row in enumerate(rows):
            lag = lag + 0.2 * (row - lag)
            np.testing.assert_allclose(m.position[i], lag, atol=1e-12)
        goal = ARM.home - 0.2
        done = bridge.move_to(goal)
        assert done.settled and np.max(np.abs(done.position[-1] - goal)) < 0.01
        steps = np.abs(np.diff(np.array(arm.commands), axis=0))
        assert steps.max() <= 0.3 / 100 * 1.001  # reset moved at reset_speed, not faster
    finally:
        stop.set()
        thread.join()


# --- end to end on loopback ------------------------------------------------------------------
def _start_fake(script: str):
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / script), "--port", str(free_port())],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    if not line.startswith("ready "):
        proc.kill()
        raise AssertionError(f"{script} did not start: {line!r}")
    return proc, line.split()[1]


@pytest.fixture
def fake_baxter():
    proc, url = _start_fake("fake_baxter_rr.py")
    try:
        yield proc, url
    finally:
        proc.terminate()
        proc.wait(10)


# (fake RR service, what it reports on exit): Baxter in position mode at full speed ratio,
# the standard robot in command_mode position_command (3)
FAKES = [("fake_baxter_rr.py", "mode 0, speed 1.0"), ("fake_std_robot_rr.py", "mode 3")]


@pytest.fixture(params=FAKES, ids=["baxter_rr_bridge", "std_robot"])
def fake_arm(request):
    script, expect = request.param
    proc, url = _start_fake(script)
    try:
        yield proc, url, expect
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.integration
def test_bridge_end_to_end_passes_check_robot(fake_arm, tmp_path):
    """Both RR shapes (auto-detected by the bridge) pass check-robot."""
    fake, url, expect = fake_arm
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router(endpoint):
        log = tmp_path / "bridge.log"
        with open(log, "w") as out:
            bridge = subprocess.Popen(
                [sys.executable, "-m", "services.rr_bridge", "--robot", "rrbaxter", "--url", url,
                 "--connect", endpoint],
                cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            )  # fmt: skip
        try:
            with open_session(ZenohSettings(connect=(endpoint,))) as s:
                wait_for_service(s, "rr_bridge", robot="rrbaxter", timeout=30)
            ctx = CliContext(settings=ZenohSettings(connect=(endpoint,)), workdir=tmp_path)
            res = CliRunner().invoke(
                commands,
                ["check-robot", "--robot", "rrbaxter", "--json", "--rate-tolerance", "0.5"],
                obj=ctx,
            )
            report = json.loads(res.output)
            failed = [c for c in report["checks"] if not c["passed"]]
            assert res.exit_code == 0 and report["passed"], failed
            names = {c["name"] for c in report["checks"]}
            assert {"state_rate", "command_response", "watchdog", "clamp", "trajectory"} <= names
        finally:
            bridge.terminate()
            assert bridge.wait(10) == 0, log.read_text()
    fake.terminate()
    out = fake.communicate(timeout=10)[0]
    assert expect in out  # the bridge put the arm in its position mode


@pytest.mark.integration
def test_bridge_reports_a_missing_rr_service_clearly(fake_baxter):
    _, url = fake_baxter
    res = subprocess.run(
        [sys.executable, "-m", "services.rr_bridge", "--url", url.replace("Baxter", "Nope"),
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2 and "cannot connect to Robot Raconteur service" in res.stderr
