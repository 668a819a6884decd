"""What every phase of the campaign shares: names, config, processes, sessions, the limit
watch and the wildcard forms of a key."""

from __future__ import annotations

import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from services.coordinator.orchestration.compose_file import REPO_ROOT
from shared import keys
from shared.codec import decode
from shared.messages import JointCommand, JointState
from shared.realtime import normal_priority
from shared.transport import ZenohSettings, open_session

REPO = Path(__file__).resolve().parents[4]
CONFIG = REPO / "config"
ROBOT, ROBOT2 = "hostile", "hostile-2"
ATTACK_SEQ = 10**9  # real-time commands of the attack carry seq >= this
ATTACKER = "hostile"  # a well-formed commander id: the lease must not mask the checks


def attack(seq: int, stamp: float, position: np.ndarray) -> JointCommand:
    """A command from the attacker, with a well-formed client id."""
    return JointCommand(seq=seq, stamp=stamp, position=position, client=ATTACKER)


@dataclass(frozen=True)
class CampaignConfig:
    flood_s: float = 5.0  # each flood
    flood_hz: float = 5000.0
    fuzz_per_key: int = 100
    probe_period_s: float = 0.05  # info asked this often during floods
    kill_trajectories: int = 6  # planned in the kill phase
    kill_length: int = 400  # rows each


class Processes:
    """Service processes of the campaign, logged to files, all stopped on exit."""

    def __init__(self, logdir: Path) -> None:
        self.logdir, self.procs = logdir, {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        out = open(self.logdir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        with normal_priority():
            proc = subprocess.Popen(
                [sys.executable, "-m", *args], cwd=REPO, stdout=out, stderr=subprocess.STDOUT
            )
        self.procs[name] = (proc, out)
        return proc

    def stop(self, name: str, sig: int = signal.SIGTERM) -> None:
        proc, out = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        out.close()

    def crashed(self) -> list[str]:
        return [n for n, (p, _) in self.procs.items() if p.poll() is not None]

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)


def session(endpoint: str, config_file: str | None = None) -> zenoh.Session:
    """A client session; retries while the router process is still starting."""
    return open_session(ZenohSettings(connect=(endpoint,), config_file=config_file), 60.0)


def write_models(directory: Path) -> None:
    """Untrained checkpoints of the paper's size (the kinds' default architectures: T = 50;
    4 forward, 2 inverse GRU layers of 16) for this arm, written by the inference service's
    trainer (`train KIND --untrained`: its interface, not its internals): the campaign tests
    robustness, not accuracy, but the time of a request at the caps and the cost of a stream
    flood depend on the size."""
    directory.mkdir(parents=True, exist_ok=True)
    for kind in ("forward", "inverse"):
        argv = [sys.executable, "-m", "services.inference.train", kind, "--untrained",
                "--out", str(directory / f"{kind}.pt")]  # fmt: skip
        subprocess.run(argv, cwd=REPO_ROOT, check=True, capture_output=True, timeout=300)


class LimitWatch:
    """Every JointState of the watched robots against the joint limits (+ a tolerance for the
    measured position: link overshoot on a clamped command)."""

    def __init__(self, session: zenoh.Session, robots: list[str], lower, upper, tol=0.05):
        self.lower, self.upper, self.tol = lower, upper, tol
        self.violations = self.samples = 0
        self.attack_applied = 0  # states applying a real-time command of the wildcard attack
        self._subs = [session.declare_subscriber(keys.robot_state(r), self._on) for r in robots]

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            s = decode(sample.payload.to_bytes(), JointState)
        except Exception:
            return
        self.samples += 1
        q, a = s.position, s.applied
        if (
            np.any(q < self.lower - self.tol) or np.any(q > self.upper + self.tol)
            or np.any(a < self.lower) or np.any(a > self.upper)
        ):  # fmt: skip
            self.violations += 1
        if s.command_seq >= ATTACK_SEQ and s.command_seq % 2 == 1:  # odd: wildcard attacks
            self.attack_applied += 1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def wildcard_forms(key: str) -> list[str]:
    """Every wider expression an attacker could use to reach `key` (not the key itself)."""
    parts = key.split("/")
    forms = {key + "/**", "**"}
    for i in range(len(parts)):
        forms.add("/".join([*parts[:i], "*", *parts[i + 1 :]]))
        forms.add("/".join([*parts[:i], "**"]))
        if len(parts[i]) > 2:
            forms.add("/".join([*parts[:i], parts[i][:2] + "$*", *parts[i + 1 :]]))
    forms.discard(key)
    return sorted(forms)
