"""A bridge process on a fake Robot Raconteur server, watched over Zenoh: the harness of the
fault tests (tests/test_rr_bridge.py, tests/test_fault_clients.py). The fakes are the
timing-faithful servers of this folder (baxter_rr.py, std_robot_rr.py), run as processes;
the fixtures `fake` and `faulty` (tests/conftest.py) start them and stop everything after.

    r = faulty("std_robot_rr.py", ("--robot", "baxter-left")).up()   # fake + bridge, announced
    r.signal(signal.SIGUSR1)            # the fake's e-stop
    r.wait_flag(FLAG_FAULT)             # a published state flags it
    r.info().parameters["fault"]        # the bridge's reason
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from shared import keys
from shared.codec import decode
from shared.messages import InfoRequest, JointState, RobotInfo
from shared.transport import ZenohSettings, free_port, open_session, request, wait_for_service

REPO = Path(__file__).resolve().parents[2]


def start_fake(script: str, *args: str) -> tuple[subprocess.Popen, str]:
    """Start tests/fakes/<script> on a free port; (process, its rr+tcp URL)."""
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "fakes" / script), "--port", str(free_port()), *args],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    if not line.startswith("ready "):
        proc.kill()
        raise AssertionError(f"{script} did not start: {line!r}")
    return proc, line.split()[1]


def stop_fake(proc: subprocess.Popen) -> dict:
    """Stop a fake; what it saw (its last stdout line, JSON)."""
    proc.terminate()
    out = proc.communicate(timeout=10)[0]
    return json.loads(out.strip().splitlines()[-1])


class BridgeProcess:
    """`python -m services.rr_bridge` on `url` as robot `robot`, its output in `log`."""

    def __init__(self, url: str, robot: str, endpoint: str, log: Path, *args: str):
        self.log = log
        with open(log, "w") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.rr_bridge", "--robot", robot, "--url", url,
                 "--connect", endpoint, *args],
                cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            )  # fmt: skip

    def stop(self, code: int = 0) -> float:
        """SIGTERM; the exit code must be `code`. Returns how long the exit took, s."""
        t0 = time.monotonic()
        self.proc.terminate()
        assert self.proc.wait(10) == code, self.log.read_text()
        return time.monotonic() - t0


class BridgedRobot:
    """A running bridge on a fake, watched over Zenoh: its states, info, the fake's process."""

    def __init__(self, fake, tmp_path: Path, endpoint: str, script: str, fake_args=(),
                 bridge_args=()):  # fmt: skip
        self.url = fake(script, *fake_args)
        self.fake = fake.procs[-1]
        self.robot = f"f{len(fake.procs)}{script[:3]}"
        self.endpoint = endpoint
        log = tmp_path / f"bridge-{self.robot}.log"
        self.bridge = BridgeProcess(self.url, self.robot, endpoint, log, *bridge_args)
        self.session = open_session(ZenohSettings(connect=(endpoint,)))
        self.states: list[JointState] = []
        self._sub = self.session.declare_subscriber(keys.robot_state(self.robot), self._on)

    def _on(self, sample) -> None:
        self.states.append(decode(sample.payload.to_bytes(), JointState, {"J": 7}))

    def up(self) -> BridgedRobot:
        wait_for_service(self.session, "rr_bridge", robot=self.robot, timeout=30)
        return self

    def info(self) -> RobotInfo:
        return request(self.session, keys.robot_info(self.robot), InfoRequest(), RobotInfo, 5.0)

    def wait_flag(self, flag: int, present: bool = True, timeout: float = 5.0) -> JointState:
        t_end, n = time.monotonic() + timeout, len(self.states)
        while time.monotonic() < t_end:
            new = self.states[n:]
            hit = [st for st in new if bool(st.flags & flag) == present]
            if hit:
                return hit[-1]
            time.sleep(0.02)
        raise AssertionError(f"no state with flag {flag} {'set' if present else 'clear'}")

    def signal(self, sig) -> None:
        os.kill(self.fake.pid, sig)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
