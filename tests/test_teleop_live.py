"""One q_d source per robot, and the keyboard screen in a pseudo-terminal (real processes)."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared import keys
from shared.codec import decode
from shared.messages import DesiredSetpoint
from shared.transport import Router, ZenohSettings, free_port, open_session, wait_for_service

REPO = Path(__file__).resolve().parents[1]
ROBOT = "onesource"


class Setpoints:
    """Every DesiredSetpoint on the robot's teleop/desired, decoded off Zenoh's thread."""

    def __init__(self, session) -> None:
        self.raw: list[bytes] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.teleop_desired(ROBOT), self._put)

    def _put(self, sample) -> None:
        with self.lock:
            self.raw.append(sample.payload.to_bytes())

    def since(self, n: int = 0) -> list[DesiredSetpoint]:
        with self.lock:
            raw = self.raw[n:]
        return [decode(r, DesiredSetpoint, {"J": 7}) for r in raw]

    def count(self) -> int:
        with self.lock:
            return len(self.raw)


def teleop(endpoint: str, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.teleop", "--robot", ROBOT, "--connect", endpoint,
         *extra],
        cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def network():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(endpoint)
    session = open_session(ZenohSettings(connect=(endpoint,)))
    try:
        yield endpoint, session
    finally:
        session.close()
        router.close()


@pytest.mark.integration
@pytest.mark.slow  # ~25-50 s; the standby rule is unit-tested in test_teleop_service
def test_second_teleop_stands_by_and_takes_over_when_the_first_stops(network, tmp_path):
    endpoint, session = network
    first = teleop(endpoint, tmp_path / "first.log", "--instance", "first")
    second = None
    try:
        wait_for_service(session, "teleop", ROBOT, timeout=60)
        sp = Setpoints(session)
        second = teleop(endpoint, tmp_path / "second.log", "--instance", "second")
        assert wait_for(lambda: "standing by" in (tmp_path / "second.log").read_text(), 60), (
            tmp_path / "second.log"
        ).read_text()
        n0 = sp.count()
        time.sleep(1.0)
        sources = {m.source for m in sp.since(n0)}
        assert sources == {"first"}, sources  # one publisher: 100 Hz, not 200
        rate = len(sp.since(n0)) / 1.0
        assert rate < 130, rate
        assert stop(first) == 0
        n1 = sp.count()
        assert wait_for(lambda: any(m.source == "second" for m in sp.since(n1)), 30)
        assert "taking over" in (tmp_path / "second.log").read_text()
    finally:
        stop(first)
        if second is not None:
            assert stop(second) == 0
        sp.sub.undeclare()


class Pty:
    """A child process on a pseudo-terminal: what it draws, keys we type."""

    def __init__(self, argv: list[str]) -> None:
        self.master, slave = pty.openpty()
        os.set_blocking(self.master, False)
        self.proc = subprocess.Popen(
            argv, cwd=REPO, stdin=slave, stdout=slave, stderr=slave, close_fds=True,
            env={**os.environ, "COLUMNS": "120", "LINES": "40", "TERM": "xterm-256color"},
        )  # fmt: skip
        os.close(slave)
        self.out = b""

    def read(self, seconds: float) -> str:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if select.select([self.master], [], [], 0.05)[0]:
                try:
                    self.out += os.read(self.master, 65536)
                except OSError:  # the child closed the terminal
                    break
        return self.out.decode(errors="replace")

    def expect(self, text: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.read(0.2):
                return self.out.decode(errors="replace")
        raise AssertionError(
            f"{text!r} not on screen:\n{self.out.decode(errors='replace')[-3000:]}"
        )

    def type(self, data: bytes) -> None:
        os.write(self.master, data)

    def wait(self, timeout: float) -> int | None:
        """The exit code, reading the screen meanwhile (a full terminal blocks the child)."""
        end = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < end:
            self.read(0.1)
        return self.proc.poll()

    def close(self) -> int:
        rc = stop(self.proc)
        os.close(self.master)
        return rc


@pytest.mark.integration
@pytest.mark.slow  # ~35-70 s; keys -> twists are unit-tested in test_teleop_keyboard
def test_keyboard_screen_in_a_pty_feeds_the_running_teleop(network, tmp_path):
    """With a teleop service running (as `flextrack up` starts one), the keyboard teleop
    becomes its input: the screen says so and shows keys, speed, deadman and the arm's
    state; the Up arrow moves the tool along +x (not +y); a second keyboard is refused
    (one input at a time), and q quits cleanly."""
    endpoint, session = network
    service = teleop(endpoint, tmp_path / "service.log", "--instance", "svc")
    term = None
    try:
        wait_for_service(session, "teleop", ROBOT, timeout=60)
        sp = Setpoints(session)
        term = Pty([sys.executable, "-m", "services.teleop", "--robot", ROBOT, "--connect",
                    endpoint, "--keyboard", "--speed", "0.04"])  # fmt: skip
        screen = term.expect("input for teleop service svc", 60)
        for text in ("Up / Down", "speed up / down", "quit", "deadman", "linear 0.040 m/s",
                     "no robot state", "router"):  # fmt: skip
            assert text in screen, text
        n0 = sp.count()
        for _ in range(40):  # an auto-repeating Up arrow, 40 x 25 ms
            term.type(b"\x1b[A")
            time.sleep(0.025)
        moving = [m for m in sp.since(n0) if m.status == "ok"]
        assert moving, [m.status for m in sp.since(n0)][-5:]
        v = np.array([m.commanded for m in moving])
        assert np.allclose(v[:, 3], 0.04) and np.allclose(v[:, 4], 0.0)  # +x, never +y
        term.type(b"+")
        term.expect("linear 0.060 m/s", 10)
        # a second keyboard for the same service would interleave its twists: refused
        second = Pty([sys.executable, "-m", "services.teleop", "--robot", ROBOT,
                      "--connect", endpoint, "--keyboard"])  # fmt: skip
        try:
            second.expect("one input at a time", 60)
            assert second.wait(15) == 1
        finally:
            second.close()
        n1 = sp.count()
        for _ in range(40):  # the first keyboard still drives, alone
            term.type(b"\x1b[A")
            term.read(0.025)
        assert any(m.status == "ok" for m in sp.since(n1))
        term.type(b"q")
        assert term.wait(15) == 0
        assert service.poll() is None  # the service keeps running for the next input
    finally:
        if term is not None:
            term.close()
        assert stop(service) == 0
